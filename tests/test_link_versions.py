"""The installed spherov2 and bleak are the versions the link was tested with, and still have
the private parts and signatures pyrobot.link relies on (a newer release may rename them)."""

from __future__ import annotations

import importlib.metadata
import inspect
import re
import tomllib
from pathlib import Path

import pytest

from pyrobot.link import BLEAK_ADAPTER_PRIVATES, TOY_PRIVATES

ROOT = Path(__file__).resolve().parents[1]


def _version(dist: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", importlib.metadata.version(dist))[:3])


def _pins() -> dict[str, str]:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    return {re.split(r"[<>=\[ ]", d, maxsplit=1)[0]: d for d in deps}


@pytest.mark.parametrize("dist, lo, hi", [("spherov2", (0, 12, 1), (0, 13)), ("bleak", (3, 1), (4,))])
def test_installed_versions_are_the_pinned_tested_ranges(dist, lo, hi) -> None:
    assert lo <= _version(dist) < hi
    pin = _pins()[dist].replace(" ", "")
    assert f">={'.'.join(map(str, lo))}" in pin and f"<{'.'.join(map(str, hi))}" in pin


def test_spherov2_still_has_the_private_parts_the_link_uses() -> None:
    from spherov2.adapter.bleak_adapter import BleakAdapter
    from spherov2.toy import Toy

    # AdapterBleak sets these in place of spherov2's __init__ and cleans them up in close
    used = set(BleakAdapter.__init__.__code__.co_names) | set(BleakAdapter.close.__code__.co_names)
    for name in BLEAK_ADAPTER_PRIVATES:
        assert name in used or hasattr(BleakAdapter, name), name
    assert callable(BleakAdapter._BleakAdapter__execute)
    # the link's teardown frees spherov2's sender thread through its queue; PacedBOLT wraps
    # that thread's body (started by __enter__) and fails the answers waited for when it ends
    assert "_Toy__packet_queue" in Toy.__init__.__code__.co_names
    for name in TOY_PRIVATES:
        assert name in set(Toy.__init__.__code__.co_names) | set(Toy.__enter__.__code__.co_names), name
    assert callable(Toy._Toy__process_packet)
    # the BOLT toy's hooks: answer timeout and errors, power commands and sleep listeners
    from spherov2.toy.bolt import BOLT

    assert list(inspect.signature(Toy._wait_packet).parameters) == ["self", "key", "timeout", "check_error"]
    for name in (
        "wake",
        "get_battery_voltage",
        "get_battery_voltage_state",
        "add_will_sleep_notify_listener",
        "add_did_sleep_notify_listener",
        "drive_with_heading",
        "set_all_leds_with_8_bit_mask",
        "draw_compressed_frame_player_fill",
    ):
        assert hasattr(BOLT, name), name


def test_bleak_takes_bluez_options_and_a_backend() -> None:
    import bleak

    for cls in (bleak.BleakClient, bleak.BleakScanner):
        params = inspect.signature(cls.__init__).parameters
        assert "bluez" in params and "backend" in params, cls
    assert "timeout" in inspect.signature(bleak.BleakClient.__init__).parameters


def test_spherov2s_tcp_adapter_still_has_the_private_parts_the_link_overrides() -> None:
    from spherov2.adapter.tcp_adapter import get_tcp_adapter

    cls = get_tcp_adapter("127.0.0.1", 1)
    # tcp_adapter_class overrides the receiver and the request, and reads the state they share
    assert callable(cls._TCPAdapter__recv) and callable(cls._TCPAdapter__send)
    names = set(cls.__init__.__code__.co_names) | set(cls._TCPAdapter__send.__code__.co_names)
    for name in (
        "_TCPAdapter__socket",
        "_TCPAdapter__sequence",
        "_TCPAdapter__sequence_wait",
        "_TCPAdapter__thread",
        "_TCPAdapter__recv",
        "_TCPAdapter__send",
    ):
        assert name in names, name
