"""``peghole detect IMAGE...``: the hole detector on your own images."""

from __future__ import annotations

import json
from pathlib import Path

import click


@click.command("detect")
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--model", default=None,
              help="ONNX detector file (default: the config's, 'builtin').")
@click.option("--threshold", type=float, default=None,
              help="Score threshold (default: the config's).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Write an overlay PNG per image into this folder.")
@click.option("-c", "--config", "config_path", type=click.Path(path_type=Path), default=None,
              help="YAML config file (its `detect` section is used).")
@click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
              help="Override one config value (repeatable), e.g. --set detect.nms_iou=0.3.")
def detect_cmd(images, model, threshold, as_json, out_dir, config_path, overrides):
    """Run the hole detector on your own images (8-bit grey or colour PNG/JPEG...).

    Prints per image the boxes (x0 y0 x1 y1, pixels), scores and sub-pixel hole centres.
    """
    from peghole_cli.commands.common import load
    from peghole_cli.errors import InputError
    from peghole_cli.stages.detect import overlay
    from peghole_cli.vision.detector import HoleDetector, check_image_file, read_image

    _, cfg = load(config_path, overrides)
    dc = cfg.detect
    thr = dc.score_threshold if threshold is None else threshold
    if not 0.0 < thr < 1.0:
        raise InputError(f"--threshold must lie in (0, 1), got {thr}")
    if out_dir is not None:
        _check_out_dir(out_dir)
    limits = (cfg.limits.image_max_pixels, cfg.limits.image_max_side_px,
              cfg.limits.image_max_file_bytes)
    # Every input checked before any work, from its header (nothing decoded yet); then one
    # image in memory at a time, however many are given.
    for p in images:
        check_image_file(p, *limits)
    det = HoleDetector(model or dc.model, score_threshold=thr, nms_iou=dc.nms_iou,
                       threads=dc.threads)
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--out {out_dir}: cannot be created ({exc.strerror})") from None
    result = []
    for path in images:
        gray = read_image(path, *limits)
        dets = det.detect(gray)
        result.append({"image": str(path), "width": gray.shape[1], "height": gray.shape[0],
                       "ms": round(det.last_ms, 2), "detections": [d.to_json() for d in dets]})
        if out_dir is not None:
            import cv2

            cv2.imwrite(str(out_dir / f"{path.stem}_detect.png"), overlay(gray, dets))
    if as_json:
        click.echo(json.dumps({"model": str(det.model_path), "images": result}, indent=2))
        return 0
    for r in result:
        click.echo(f"{r['image']}  ({r['width']}x{r['height']}, {len(r['detections'])} holes, "
                   f"{r['ms']:.1f} ms)")
        if r["detections"]:
            click.echo(f"  {'#':>2} {'score':>6}  {'x0':>7} {'y0':>7} {'x1':>7} {'y1':>7}  "
                       f"{'cx':>9} {'cy':>9} {'sigma':>6}")
        for k, d in enumerate(r["detections"]):
            b = d["box_xyxy"]
            c = d["centroid_xy"]
            cs = (f"{c[0]:9.3f} {c[1]:9.3f} {d['centroid_sigma_px']:6.3f}" if c
                  else f"{'-':>9} {'-':>9} {'-':>6}")
            click.echo(f"  {k:>2} {d['score']:6.3f}  {b[0]:7.1f} {b[1]:7.1f} {b[2]:7.1f} "
                       f"{b[3]:7.1f}  {cs}")
    return 0


def _check_out_dir(out_dir: Path) -> None:
    """--out is a folder, or can be made one (checked before any image is read)."""
    import os

    from peghole_cli.errors import InputError

    if out_dir.exists() or out_dir.is_symlink():
        if not out_dir.is_dir():
            raise InputError(f"--out {out_dir}: exists and is not a folder")
        if not os.access(out_dir, os.W_OK | os.X_OK):
            raise InputError(f"--out {out_dir}: not writable")
        return
    anc = out_dir.absolute().parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir() or not os.access(anc, os.W_OK | os.X_OK):
        raise InputError(f"--out {out_dir}: cannot be created under {anc}")
