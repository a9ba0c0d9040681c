"""The docs: generated references up to date, no path outside the repository, every relative
link (and its anchor) and every repository path named in the text existing, every ``flock``
command and option they name existing, BENCHMARKS.md under 10 KB.

Each check is a function over a checkout's files that returns its offenders, so that it is
run once on this checkout and once on a planted bad doc: a check that finds nothing in a bad
doc fails too.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from deploy.cli import FlockParser, build_parser
from deploy.reference import REFERENCES, REGENERATE, render_cli, unit_of

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS_MAX_BYTES = 10_000


def docs(root: Path) -> list[Path]:
    """Every Markdown file a reader meets: the top level's (README.md, BENCHMARKS.md, ...)
    and everything under docs/."""
    return sorted([*root.glob("*.md"), *(root / "docs").rglob("*.md")])


def _prose(text: str) -> str:
    """``text`` without fenced code blocks (their lines blanked, so line numbers hold)."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith(("```", "~~~")):
            fenced = not fenced
            out.append("")
            continue
        out.append("" if fenced else line)
    return "\n".join(out)


# An absolute path in a scratch or home folder, where a fresh clone has nothing. Preceded by
# neither a word character nor a URL's "/", ":" or ".": https://host/tmp/x is not a path here.
# Allowed: the temporary folder itself named as a default (``/tmp``, no file in it) and the
# software's own files there (``/tmp/visflock-bt-hci0.lock``, the adapter locks).
OUTSIDE = re.compile(r"(?<![\w.:/~-])(?:/(?:work|home|root|Users|mnt|scratch)(?=/|\b)|/(?:var/)?tmp/(?!visflock-)|~/)")
PARENT = re.compile(r"(?<![\w.])(?:\.\./)+[\w.\-/]*")


def outside_paths(root: Path) -> list[str]:
    """``file:line: path`` for each path a doc names outside the checkout ``root``: absolute
    scratch or home paths, the checkout's own absolute path, and ``../`` paths that climb
    out of ``root`` from the doc's folder (``../figures/x.png`` from docs/explanations/ is
    inside, and fine)."""
    bad = []
    for doc in docs(root):
        rel = doc.relative_to(root)
        for n, line in enumerate(doc.read_text(encoding="utf-8").splitlines(), 1):
            for m in OUTSIDE.finditer(line):
                bad.append(f"{rel}:{n}: {line[m.start() : m.start() + 40].split()[0]}")
            if str(root) in line:
                bad.append(f"{rel}:{n}: {root}")
            for m in PARENT.finditer(line):
                target = (doc.parent / m.group(0)).resolve()
                if not target.is_relative_to(root.resolve()):
                    bad.append(f"{rel}:{n}: {m.group(0)}")
    return bad


LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REF_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.MULTILINE)
CODE_SPAN = re.compile(r"(`+).*?\1")


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(doc: Path) -> set[str]:
    """The anchors of a Markdown file: its headings' (a repeated heading gets ``-1``,
    ``-2``, ...) and explicit ``<a id=...>`` / ``<a name=...>``."""
    text = _prose(doc.read_text(encoding="utf-8"))
    out: set[str] = set()
    counts: dict[str, int] = {}
    for m in re.finditer(r"^#{1,6}\s+(.+?)\s*#*\s*$", text, re.MULTILINE):
        base = github_slug(m.group(1))
        n = counts.get(base, 0)
        counts[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    out.update(re.findall(r"<a\s+(?:id|name)=\"([^\"]+)\"", text))
    return out


def broken_links(root: Path) -> list[str]:
    """``file:line: target`` for each relative link (or image) of a doc whose file does not
    exist inside ``root``, or whose ``#anchor`` is not a heading of a Markdown target.
    Links with a scheme (``https:``, ``mailto:``) are not followed."""
    bad = []
    root = root.resolve()
    for doc in docs(root):
        rel = doc.relative_to(root)
        for n, line in enumerate(_prose(doc.read_text(encoding="utf-8")).splitlines(), 1):
            line = CODE_SPAN.sub("", line)
            for target in [*LINK.findall(line), *REF_LINK.findall(line)]:
                if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target):
                    continue
                path, _, anchor = target.partition("#")
                dest = (doc.parent / path).resolve() if path else doc
                if not dest.is_relative_to(root) or not dest.exists():
                    bad.append(f"{rel}:{n}: {target} (no such file)")
                elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                    bad.append(f"{rel}:{n}: {target} (no such heading in {dest.relative_to(root)})")
    return bad


# A path in the checkout named in a doc's text: a top-level folder, then anything up to a
# word character, ``*`` (a glob) or ``@`` (a systemd template).
REPO_PATH = re.compile(r"(?<![\w./-])((?:shared|sim|administrator|pyrobot|deploy|tests|docs|\.ci)/[\w./@*-]*[\w*@])")


def missing_paths(root: Path, skip: tuple[str, ...] = ()) -> list[str]:
    """``file:line: path`` for each repository path a doc names (``deploy/run/config.py``,
    ``docs/figures/scenes/scene-*.png``) that does not exist in ``root`` (a glob: matches
    nothing). ``skip``: docs (relative paths) not checked."""
    bad = []
    for doc in docs(root):
        rel = doc.relative_to(root).as_posix()
        if rel in skip:
            continue
        for n, line in enumerate(doc.read_text(encoding="utf-8").splitlines(), 1):
            for path in REPO_PATH.findall(line):
                found = any(root.glob(path)) if "*" in path else (root / path).exists()
                if not found:
                    bad.append(f"{rel}:{n}: {path}")
    return bad


def _commands(doc: Path) -> list[tuple[int, str]]:
    """``(line, command)`` of every ``flock ...`` a doc names: a code span, or a line of a
    code block (continued with a trailing backslash, its comment dropped)."""
    out, fenced, pending = [], False, None
    for n, line in enumerate(doc.read_text(encoding="utf-8").splitlines(), 1):
        if line.lstrip().startswith(("```", "~~~")):
            fenced, pending = not fenced, None
            continue
        if not fenced:
            out += [(n, m.group(1)) for m in re.finditer(r"`((?:\.venv/bin/)?flock(?: [^`]+)?)`", line)]
            continue
        text = line.split(" #")[0].strip()
        if pending is not None:
            pending = (pending[0], pending[1] + " " + text.rstrip("\\"))
        elif re.match(r"(?:\.venv/bin/)?flock\b", text):
            pending = (n, text.rstrip("\\"))
        if pending is not None and not text.endswith("\\"):
            out.append(pending)
            pending = None
    return out


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next((a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction)), {})


def unknown_commands(root: Path, parser: argparse.ArgumentParser | None = None) -> list[str]:
    """``file:line: what`` for each ``flock`` subcommand or ``--option`` a doc names that the
    parser does not have. The words after ``flock`` are followed down the subcommands; a
    placeholder (``COMMAND``, ``delay|yaw``, ``...``) for a subcommand ends the check; every
    ``--option`` after the command reached must be one of its own (exactly: no abbreviation)."""
    parser = parser if parser is not None else build_parser()
    bad = []
    for doc in docs(root):
        for n, command in _commands(doc):
            words, p, path = command.split()[1:], parser, "flock"
            while words and _subparsers(p) and not words[0].startswith("-"):
                if words[0] not in _subparsers(p):
                    break
                p, path = _subparsers(p)[words[0]], f"{path} {words.pop(0)}"
            if words and _subparsers(p) and not words[0].startswith("-"):
                if re.fullmatch(r"[a-z][a-z-]*", words[0]):
                    bad.append(f"{doc.relative_to(root)}:{n}: {path} has no subcommand {words[0]!r}")
                continue  # which subcommand's options follow is not known
            options = {o for a in p._actions for o in a.option_strings}
            for word in words:
                option = word.split("=", 1)[0].rstrip(",.;:)")
                if option.startswith("--") and len(option) > 2 and option not in options:
                    bad.append(f"{doc.relative_to(root)}:{n}: {path} has no option {option}")
    return bad


def oversized_benchmarks(root: Path) -> list[str]:
    path = root / "BENCHMARKS.md"
    size = path.stat().st_size if path.exists() else 0
    return [f"BENCHMARKS.md is {size} bytes (at most {BENCHMARKS_MAX_BYTES})"] if size > BENCHMARKS_MAX_BYTES else []


def stale_references(root: Path) -> list[str]:
    return [
        rel
        for rel, render in REFERENCES.items()
        if not (root / rel).exists() or (root / rel).read_text(encoding="utf-8") != render()
    ]


# --- this checkout ------------------------------------------------------------------------


def test_generated_references_are_up_to_date():
    stale = stale_references(ROOT)
    assert not stale, f"{', '.join(stale)} out of date with the code: run `{REGENERATE}` and commit the result"


def test_no_doc_names_a_path_outside_the_repository():
    bad = outside_paths(ROOT)
    assert not bad, "paths outside the repository (a fresh clone has none of them):\n" + "\n".join(bad)


def test_every_relative_link_resolves():
    bad = broken_links(ROOT)
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_every_repository_path_named_exists():
    bad = missing_paths(ROOT)
    assert not bad, "paths the docs name that the checkout does not have:\n" + "\n".join(bad)


def test_every_flock_command_and_option_named_exists():
    bad = unknown_commands(ROOT)
    assert not bad, "commands or options the docs name that flock does not have:\n" + "\n".join(bad)


def test_benchmarks_under_10_kb():
    assert not oversized_benchmarks(ROOT), oversized_benchmarks(ROOT)


def test_the_docs_are_found():
    found = {p.relative_to(ROOT).as_posix() for p in docs(ROOT)}
    assert {"README.md", "BENCHMARKS.md", *REFERENCES} <= found


# --- each check on a planted bad doc --------------------------------------------------------


@pytest.fixture
def checkout(tmp_path: Path) -> Path:
    """A minimal checkout: a README, a BENCHMARKS.md, docs/guide/a.md with a heading twice,
    docs/figures/x.png, all clean."""
    (tmp_path / "docs" / "guide").mkdir(parents=True)
    (tmp_path / "docs" / "figures").mkdir()
    (tmp_path / "docs" / "figures" / "x.png").write_bytes(b"")
    (tmp_path / "README.md").write_text(
        "# Top\n\nSee [a](docs/guide/a.md#usage-1), https://example.org/tmp/x and the locks in "
        "`/tmp` (`/tmp/visflock-bt-hci0.lock`).\n",
        encoding="utf-8",
    )
    (tmp_path / "BENCHMARKS.md").write_text(
        "# Bench\n\n`flock sim bench --json`, `flock COMMAND --help`, `flock calibrate delay|yaw --fleet`\n\n"
        "```sh\nflock run --robots 10 \\\n    --out runs/x   # a run\n```\n",
        encoding="utf-8",
    )
    (tmp_path / "docs" / "guide" / "a.md").write_text(
        "# The `flock sim` guide\n\n## Usage\n\n## Usage\n\n![x](../figures/x.png) [top](../../README.md#top) "
        "[self](#the-flock-sim-guide)\n\nFigures in `docs/figures/x*.png`, this page docs/guide/a.md.\n\n"
        "```sh\ncat [not](a/link.md)\n```\n",
        encoding="utf-8",
    )
    return tmp_path


def test_a_clean_checkout_passes_every_check(checkout: Path):
    assert outside_paths(checkout) == []
    assert broken_links(checkout) == []
    assert unknown_commands(checkout) == []
    assert missing_paths(checkout) == []
    assert oversized_benchmarks(checkout) == []


@pytest.mark.parametrize(
    "text",
    [
        "results in /work/main/runs/x",
        "a scratch script, /tmp/rb/run.py",
        "--out /tmp/rb",
        "`~/lab/fleet.toml`",
        "see ../../../../other-checkout/notes.md",
        "/home/someone/bench.txt",
    ],
)
def test_a_path_outside_is_found(checkout: Path, text: str):
    (checkout / "docs" / "guide" / "bad.md").write_text(f"# Bad\n\n{text}\n", encoding="utf-8")
    assert [b.split(": ", 1)[0] for b in outside_paths(checkout)] == ["docs/guide/bad.md:3"]


def test_the_checkouts_own_path_is_found(checkout: Path):
    (checkout / "BENCHMARKS.md").write_text(f"# Bench\n\nin {checkout}/runs\n", encoding="utf-8")
    assert outside_paths(checkout)


@pytest.mark.parametrize(
    "link",
    [
        "[gone](missing.md)",
        "![gone](../figures/y.png)",
        "[far](../../../x.md)",
        "[no heading](a.md#nowhere)",
        "[second usage](a.md#usage-2)",
        "[here](#nothing)",
        "[ref]: missing/ref.md",
    ],
)
def test_a_broken_link_is_found(checkout: Path, link: str):
    (checkout / "docs" / "guide" / "bad.md").write_text(f"# Bad\n\n{link}\n", encoding="utf-8")
    assert [b.split(": ", 1)[0] for b in broken_links(checkout)] == ["docs/guide/bad.md:3"]


@pytest.mark.parametrize(
    "text",
    [
        "`flock sim swep --out runs/x`",
        "`flock run --robotz 3`",
        "`flock runn`",
        "```sh\nflock loop scale --robots 4 \\\n    --hostz 2\n```",
        "`.venv/bin/flock sim bench --jsn`",
    ],
)
def test_an_unknown_command_or_option_is_found(checkout: Path, text: str):
    (checkout / "docs" / "guide" / "bad.md").write_text(f"# Bad\n\n{text}\n", encoding="utf-8")
    assert [b.split(":", 1)[0] for b in unknown_commands(checkout)] == ["docs/guide/bad.md"]


@pytest.mark.parametrize(
    "text", ["see docs/model.md.", "`deploy/runconfig.py`", "in docs/figures/y*.png", "(sim/nothing/)"]
)
def test_a_missing_repository_path_is_found(checkout: Path, text: str):
    (checkout / "docs" / "guide" / "bad.md").write_text(f"# Bad\n\n{text}\n", encoding="utf-8")
    assert [b.split(": ", 1)[0] for b in missing_paths(checkout)] == ["docs/guide/bad.md:3"]
    assert missing_paths(checkout, skip=("docs/guide/bad.md",)) == []


def test_oversized_benchmarks_are_found(checkout: Path):
    (checkout / "BENCHMARKS.md").write_text("x" * (BENCHMARKS_MAX_BYTES + 1), encoding="utf-8")
    assert oversized_benchmarks(checkout)


def test_a_stale_reference_is_found(tmp_path: Path):
    for rel, render in REFERENCES.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(render(), encoding="utf-8")
    assert stale_references(tmp_path) == []
    first = next(iter(REFERENCES))
    (tmp_path / first).write_text((tmp_path / first).read_text(encoding="utf-8") + "edited by hand\n", encoding="utf-8")
    assert stale_references(tmp_path) == [first]


# --- the generator on a parser of known shape --------------------------------------------


def test_the_cli_reference_walks_the_parser_and_leaves_internal_commands_out(monkeypatch: pytest.MonkeyPatch):
    parser = FlockParser(prog="flock")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("go", help="drive | fast")
    p.add_argument("--speed-m-s", type=float, default=0.14, help="cruise speed (default %(default)s)")
    p.add_argument("--mode", choices=("a", "b"), default="a")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--secret", help=argparse.SUPPRESS)
    sub.add_parser("go-internal", description="started by go")  # no help: hidden from --help
    monkeypatch.setenv("COLUMNS", "20")  # format_help would wrap to this; the reference must not
    text = render_cli(parser)
    assert "| [`flock go`](#flock-go) | drive \\| fast |" in text
    assert "| `--speed-m-s` | number | `0.14` | cruise speed (default 0.14) |" in text
    assert "| `--mode` | one of `a`, `b` | `a` |  |" in text
    assert "| `--out` | path | required |  |" in text
    assert "--secret" not in text and "go-internal" not in text
    monkeypatch.setenv("COLUMNS", "200")
    assert render_cli(parser) == text


@pytest.mark.parametrize(
    ("key", "unit"),
    [
        ("duration_s", "seconds"),
        ("slew_rate_deg_s", "degrees per second"),
        ("accel_px_s2", "pixels per second squared"),
        ("metres_per_px", "metres per pixel"),
        ("robots", ""),
        ("stale_budget_frames", ""),
    ],
)
def test_units_come_from_the_longest_suffix(key: str, unit: str):
    assert unit_of(key) == unit
