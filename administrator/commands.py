"""``flock admin ...``: the administrator's vision on single images, the palette (``flock admin
bench``, which needs the simulated camera, is registered by :mod:`deploy.bench.commands`)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

_AXES = (
    "Image axes: x_px is the column, y_px the row (pixel centres at integers, y down); "
    "heading_rad is atan2(dy, dx) in the image, so +pi/2 points down the image; (x_px, y_px) is "
    "where the floor under the robot's centre images (vision corrects the parallax of the "
    "lights, which sit above the floor)."
)


def register(sub: argparse._SubParsersAction) -> None:
    admin = sub.add_parser("admin", help="the administrator: vision, identities, panoramas")
    asub = admin.add_subparsers(dest="admin_command", required=True, metavar="SUBCOMMAND")

    p = asub.add_parser(
        "detect",
        help="detect and identify the robots in one image",
        description="Detect, place, orient and identify robots in one image. A 16-bit "
        "single-channel PNG is read as a Bayer RG10 mosaic, an 8-bit "
        "single-channel one as Bayer RG8, a colour one as BGR8. " + _AXES,
    )
    p.add_argument("image", type=Path, help="PNG (or any image OpenCV reads)")
    p.add_argument("--config", type=Path, default=None, help="TOML file with an [admin] table")
    p.add_argument(
        "--json",
        action="store_true",
        help='print a JSON list of {"id", "x_px", "y_px", "heading_rad", "confidence"}, by id; a '
        "robot whose colours name no identity with posterior >= tracker.reacquire_confidence "
        "(0.6) is left out",
    )
    p.set_defaults(handler=_detect)

    p = asub.add_parser(
        "palette",
        help="the identity patterns in use",
        description="Each robot's front and back LED colours (LED command 0..255, hue, "
        "name); the back half of the matrix is white at the palette's level.",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML file with an [admin.palette] table")
    p.add_argument(
        "--measure",
        type=Path,
        nargs="+",
        default=None,
        metavar="IMAGE",
        help="instead, measure the hue the camera sees for each colour in these images (robots "
        "identified with confidence >= 0.9), for vision.measured_hues_deg",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(handler=_palette)


def _config(path: Path | None):
    from administrator.config import load_admin_config

    return load_admin_config(path)


def _detect(args: argparse.Namespace) -> int:
    import dataclasses

    from administrator.pipeline import Administrator
    from administrator.sources import read_image
    from administrator.tracking import TRACKED

    cfg = _config(args.config)
    frame = read_image(args.image)
    h, w = frame.image.shape[:2]
    # one still image is not a camera stream: its size is the expected one, and a bad image is
    # an error, not a counted drop
    cfg = dataclasses.replace(
        cfg,
        camera=dataclasses.replace(cfg.camera, width_px=w, height_px=h, pixel_format=frame.pixel_format),
        vision=dataclasses.replace(cfg.vision, strict=True),
    )
    result = Administrator(cfg).process(frame)
    s = result.state
    out = []
    for i in range(s.ids.shape[0]):
        if s.status[i] != TRACKED:
            continue
        out.append(
            {
                "id": int(s.ids[i]),
                "x_px": round(float(s.xy_px[i, 0]), 3),
                "y_px": round(float(s.xy_px[i, 1]), 3),
                "heading_rad": round(float(s.heading_rad[i]), 5),
                "confidence": round(float(s.confidence[i]), 4),
            }
        )
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{len(out)} robots in {args.image} ({w}x{h} {frame.pixel_format}):")
        for r in out:
            print(
                f"  id {r['id']:3d}  x {r['x_px']:8.2f}  y {r['y_px']:8.2f}  "
                f"heading {math.degrees(r['heading_rad']):7.2f} deg  confidence {r['confidence']:.3f}"
            )
    return 0


def _palette(args: argparse.Namespace) -> int:
    cfg = _config(args.config)
    if args.measure:
        return _measure(args, cfg)
    pats = [p.to_json() for p in cfg.palette.patterns()]
    if args.json:
        print(json.dumps(pats))
    else:
        print(
            f"{len(pats)} patterns from {len(cfg.palette.colours)} colours; back half matrix white at "
            f"{cfg.palette.matrix_level:.0%}"
        )
        for p in pats:
            print(
                f"  id {p['id']:3d}  front {p['front']['name']:<10s} {tuple(p['front']['rgb'])!s:<16s}"
                f"back {p['back']['name']:<10s} {tuple(p['back']['rgb'])!s}"
            )
    return 0


def _measure(args: argparse.Namespace, cfg) -> int:
    import dataclasses

    from administrator.sources import read_image
    from administrator.vision import Vision, measure_hues

    dets = []
    for path in args.measure:
        frame = read_image(path)
        h, w = frame.image.shape[:2]
        vision = Vision(dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, width_px=w, height_px=h)))
        dets.append(vision.detect(frame))
    hues = measure_hues(dets, cfg)
    nominal = [round(h, 2) for h in cfg.palette.hues_deg]
    if args.json:
        print(json.dumps({"measured_hues_deg": hues, "nominal_hues_deg": nominal, "robots": [len(d) for d in dets]}))
    else:
        for c, (m, n) in enumerate(zip(hues, nominal)):
            print(f"  colour {c}: nominal {n:6.1f} deg, measured {'-' if m is None else f'{m:6.1f}'} deg")
        if all(m is not None for m in hues):
            print(f"[admin.vision]\nmeasured_hues_deg = {json.dumps(hues)}")
        else:
            print("(some colours were not seen with confidence: no configuration line)")
    return 0
