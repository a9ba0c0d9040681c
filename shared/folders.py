"""Output folders that never destroy an earlier result without being told.

Every command that writes a folder of results calls :func:`claim_folder` before writing: a
missing or empty folder is created and used; a folder that already holds something is refused
(the error names the flag), unless the user said ``--force``.
"""

from __future__ import annotations

from pathlib import Path

from shared.errors import InputError


def claim_folder(path: Path | str, force: bool = False, flag: str = "--out") -> Path:
    """Create ``path`` (and its parents) and return it; raise InputError when it already holds
    files and ``force`` is false, or when it exists and is not a folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{flag} {path}: exists and is not a folder")
    if not force and path.is_dir() and any(path.iterdir()):
        raise InputError(
            f"{flag} {path}: not empty (it holds an earlier result; choose a new folder, or --force to write over it)"
        )
    path.mkdir(parents=True, exist_ok=True)
    return path
