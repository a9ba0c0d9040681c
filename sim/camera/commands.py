"""``flock sim render``: one simulated camera frame from poses; ``flock sim render-bench``:
what a frame costs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register_render(ssub: argparse._SubParsersAction) -> None:
    """Add ``render`` to the ``flock sim`` subcommands."""
    p = ssub.add_parser(
        "render",
        help="render one simulated camera frame from robot poses",
        description="Render robots as the overhead camera sees them. Image axes: x_px is the column, "
        "y_px the row (pixel centres at integers, y down); heading_rad is atan2(dy, dx) in the "
        "image, so +pi/2 points down the image. (x_px, y_px) is where the floor under the "
        "robot's centre images.",
    )
    p.add_argument(
        "--poses",
        required=True,
        help='JSON list of {"id", "x_px", "y_px", "heading_rad"} (optional "vx_px_s", "vy_px_s", '
        '"pitch_rad"), or @FILE to read it from a file',
    )
    p.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p.add_argument(
        "--bayer",
        action="store_true",
        help="write the raw Bayer RG10 mosaic (16-bit single-channel PNG, values 0..1023) instead "
        "of an 8-bit colour image",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the frame's sensor noise (default 0)")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML file: [render] for the camera and scene, [admin.palette] for the patterns",
    )
    p.set_defaults(handler=_render)

    b = ssub.add_parser("render-bench", help="the simulated camera's time per frame (one thread)")
    b.add_argument("--robots", type=int, default=10)
    b.add_argument("--frames", type=int, default=30)
    b.add_argument("--json", action="store_true")
    b.set_defaults(handler=_render_bench)


def _render_bench(args: argparse.Namespace) -> int:
    from sim.camera.bench import render_bench_command

    return render_bench_command(args.robots, args.frames, args.json)


def _load(args: argparse.Namespace, max_id: int):

    from shared.config import from_mapping, read_toml
    from shared.palette import PaletteConfig, with_palette_file
    from sim.camera.config import RenderConfig

    data: dict = {}
    if args.config is not None:
        data = read_toml(args.config)
    render = from_mapping(RenderConfig, data.get("render", {}), prefix="render.")
    pal_data = dict(data.get("admin", {}).get("palette", {}))
    if args.config is not None:
        pal_data = with_palette_file(pal_data, args.config.parent)
    if "robots" not in pal_data:
        # enough patterns for the ids asked for (the palette's capacity still bounds them)
        colours = pal_data.get("colours")
        capacity = (len(colours) if colours else len(PaletteConfig().colours)) ** 2
        pal_data["robots"] = min(capacity, max(PaletteConfig().robots, max_id + 1))
    palette = from_mapping(PaletteConfig, pal_data, prefix="admin.palette.")
    return render, palette


def _render(args: argparse.Namespace) -> int:
    import numpy as np

    from shared.errors import InputError
    from sim.camera.render import Renderer, demosaic_bgr8, poses_from_json

    text = args.poses
    if text.startswith("@"):
        path = Path(text[1:])
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise InputError(f"--poses {args.poses}: cannot read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"--poses: not valid JSON ({exc.msg} at {exc.pos})") from None
    poses = poses_from_json(data)
    render_cfg, palette = _load(args, max((p.id for p in poses), default=0))
    for p in poses:
        if p.id >= palette.robots:
            raise InputError(f"pose id {p.id}: the palette has patterns for ids 0..{palette.robots - 1}")
    raw = Renderer(render_cfg, palette).render_raw(poses, np.random.default_rng(args.seed))
    image = raw if args.bayer else demosaic_bgr8(raw, render_cfg.sensor.bit_depth)
    import cv2

    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), image):
        raise InputError(f"--out {args.out}: could not write the image (is it a .png path?)")
    fmt = f"BayerRG{render_cfg.sensor.bit_depth}" if args.bayer else "BGR8"
    print(
        json.dumps(
            {
                "out": str(args.out),
                "format": fmt,
                "width": int(raw.shape[1]),
                "height": int(raw.shape[0]),
                "robots": len(poses),
                "seed": args.seed,
            }
        )
    )
    return 0
