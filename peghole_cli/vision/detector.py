"""The hole detector at run time (paper §III-A): a YOLOv3-layout ONNX model run by onnxruntime.

Pipeline per image: letterbox → network → decode of the YOLOv3 heads → NMS → per box a binary
mask, an Otsu threshold and a sub-pixel centre (`peghole_cli.vision.hole_centre`).

The model contract (any model that honours it can be dropped in, DESIGN §5 "detect"):
  - one input, float32 (1, C, H, W), C = 1 (grey) or 3 (grey replicated), values x / 255;
  - one output per head, the raw darknet layout (1, A * (5 + K), H / s, W / s): for each anchor
    (tx, ty, tw, th, objectness, K class logits); the stride ``s`` of an output is read from its
    spatial size;
  - ``metadata_props`` (strings): ``peghole.detector`` = "yolov3", ``input_size`` = "W,H",
    ``strides`` = JSON list, ``anchors`` = JSON {stride: [[w, h], ...]} in network pixels,
    ``names`` = JSON list of class names, ``dataset_sha256``; optional ``letterbox`` ("center"
    (default) or "topleft"), ``image_scale`` (network px per image px: with a model whose input
    height/width are dynamic the image is resized by this factor and padded to a multiple of the
    largest stride instead of being fitted into ``input_size``) and ``pad_value`` (grey, 0-255).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from peghole_cli.config import HoleCentreConfig
from peghole_cli.errors import InputError

BUILTIN_MODEL = (Path(__file__).resolve().parent.parent / "assets" / "detector"
                 / "hole_detector.onnx")
REQUIRED_KEYS = ("input_size", "strides", "anchors", "names")


# ---------------------------------------------------------------------------- metadata


@dataclass(frozen=True)
class ModelMeta:
    """What the runtime needs to know about a model, from its ONNX ``metadata_props``."""

    input_size: tuple[int, int]
    strides: tuple[int, ...]
    anchors: dict[int, np.ndarray]
    names: tuple[str, ...]
    dataset_sha256: str = ""
    letterbox: str = "center"
    image_scale: float | None = None
    pad_value: int = 114
    extra: dict[str, str] = field(default_factory=dict)

    def to_props(self) -> dict[str, str]:
        """The string map written into ``metadata_props`` (inverse of `parse_meta`)."""
        props = dict(self.extra)
        props.update({
            "peghole.detector": "yolov3",
            "input_size": f"{self.input_size[0]},{self.input_size[1]}",
            "strides": json.dumps(list(self.strides)),
            "anchors": json.dumps({str(s): np.asarray(a).round(4).tolist()
                                   for s, a in self.anchors.items()}),
            "names": json.dumps(list(self.names)),
            "dataset_sha256": self.dataset_sha256,
            "letterbox": self.letterbox,
            "pad_value": str(self.pad_value),
        })
        if self.image_scale is not None:
            props["image_scale"] = repr(float(self.image_scale))
        return props


def parse_meta(props: dict[str, str], source: str = "model") -> ModelMeta:
    """Validate and parse a ``metadata_props`` map; a bad one is an `InputError` naming it."""
    missing = [k for k in REQUIRED_KEYS if k not in props]
    if missing:
        raise InputError(f"{source}: not a peghole detector model (metadata_props lacks "
                         f"{', '.join(missing)})")
    try:
        w, h = (int(v) for v in props["input_size"].split(","))
        strides = tuple(int(s) for s in json.loads(props["strides"]))
        anchors_raw = json.loads(props["anchors"])
        anchors = {int(s): np.asarray(a, dtype=np.float32).reshape(-1, 2)
                   for s, a in anchors_raw.items()}
        names = tuple(str(n) for n in json.loads(props["names"]))
        scale = float(props["image_scale"]) if props.get("image_scale") else None
        pad = int(props.get("pad_value", 114))
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"{source}: malformed detector metadata ({exc})") from None
    if set(anchors) != set(strides) or not names:
        raise InputError(f"{source}: detector metadata has anchors for strides {sorted(anchors)} "
                         f"but strides {list(strides)}")
    known = {*REQUIRED_KEYS, "peghole.detector", "dataset_sha256", "letterbox", "image_scale",
             "pad_value"}
    return ModelMeta((w, h), strides, anchors, names, props.get("dataset_sha256", ""),
                     props.get("letterbox", "center"), scale, pad,
                     {k: v for k, v in props.items() if k not in known})


# ---------------------------------------------------------------------------- letterbox


@dataclass(frozen=True)
class Letterbox:
    """Image → network pixels: ``x_net = scale * x_img + pad_x`` (same for y)."""

    scale: float
    pad_x: float
    pad_y: float
    net_size: tuple[int, int]

    def to_image(self, boxes_xyxy_net: np.ndarray) -> np.ndarray:
        b = np.asarray(boxes_xyxy_net, dtype=np.float64).copy()
        b[:, [0, 2]] = (b[:, [0, 2]] - self.pad_x) / self.scale
        b[:, [1, 3]] = (b[:, [1, 3]] - self.pad_y) / self.scale
        return b


def letterbox_geometry(image_hw: tuple[int, int], meta: ModelMeta, dynamic: bool) -> Letterbox:
    """Where an image of ``image_hw`` lands in the network input."""
    h, w = image_hw
    if dynamic and meta.image_scale is not None:
        s = meta.image_scale
        m = max(meta.strides)
        nw = int(np.ceil(round(w * s) / m) * m)
        nh = int(np.ceil(round(h * s) / m) * m)
    else:
        nw, nh = meta.input_size
        s = min(nw / w, nh / h)
    rw, rh = round(w * s), round(h * s)
    if meta.letterbox == "topleft":
        px, py = 0, 0
    else:
        px, py = (nw - rw) // 2, (nh - rh) // 2
    return Letterbox(s, float(px), float(py), (nw, nh))


def letterbox_image(gray: np.ndarray, lb: Letterbox, pad_value: int = 114) -> np.ndarray:
    """uint8 (H, W) image → uint8 network-size image (resized, padded)."""
    h, w = gray.shape
    rw, rh = round(w * lb.scale), round(h * lb.scale)
    if (rw, rh) != (w, h):
        gray = cv2.resize(gray, (rw, rh), interpolation=cv2.INTER_AREA)
    nw, nh = lb.net_size
    out = np.full((nh, nw), pad_value, dtype=np.uint8)
    px, py = int(lb.pad_x), int(lb.pad_y)
    out[py:py + rh, px:px + rw] = gray
    return out


# ---------------------------------------------------------------------------- decode / NMS


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def decode_head(raw: np.ndarray, stride: int, anchors_wh: np.ndarray,
                min_score: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode one YOLOv3 head (1, A*(5+K), H, W) into boxes in network pixels.

    YOLOv3 (Redmon & Farhadi 2018): bx = (σ(tx) + cx) s, bw = pw e^tw; score = σ(obj) σ(cls).
    Returns ``boxes_xyxy`` (N, 4), ``scores`` (N), ``classes`` (N) for cells scoring > min_score.
    """
    a = len(anchors_wh)
    _, ch, gh, gw = raw.shape
    k = ch // a - 5
    if k < 1 or ch != a * (5 + k):
        raise InputError(f"detector head with {ch} channels does not fit {a} anchors")
    p = raw.reshape(a, 5 + k, gh, gw)
    obj = _sigmoid(p[:, 4])
    cls = _sigmoid(p[:, 5:])
    score_all = obj[:, None] * cls
    scores = score_all.max(axis=1)
    classes = score_all.argmax(axis=1)
    ia, iy, ix = np.nonzero(scores > min_score)
    t = p[ia, :4, iy, ix].astype(np.float64)
    cx = (_sigmoid(t[:, 0]) + ix) * stride
    cy = (_sigmoid(t[:, 1]) + iy) * stride
    bw = np.exp(np.clip(t[:, 2], -10, 10)) * anchors_wh[ia, 0]
    bh = np.exp(np.clip(t[:, 3], -10, 10)) * anchors_wh[ia, 1]
    boxes = np.column_stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2])
    return boxes, scores[ia, iy, ix].astype(np.float64), classes[ia, iy, ix]


def ellipse_box(ellipse) -> np.ndarray:
    """Tight xyxy box of a cv2 RotatedRect ellipse ((cx, cy), (w, h), angle_deg)."""
    (cx, cy), (w, h), ang = ellipse
    t = np.deg2rad(ang)
    hw = np.hypot(0.5 * w * np.cos(t), 0.5 * h * np.sin(t))
    hh = np.hypot(0.5 * w * np.sin(t), 0.5 * h * np.cos(t))
    return np.array([cx - hw, cy - hh, cx + hw, cy + hh])


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (len(a), len(b)) of xyxy boxes."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-12)


def nms(boxes_xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float,
        classes: np.ndarray | None = None) -> np.ndarray:
    """Greedy non-maximum suppression (per class); indices kept, by decreasing score."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    if classes is None:
        classes = np.zeros(len(order), dtype=int)
    keep: list[int] = []
    alive = np.ones(len(order), dtype=bool)
    iou = box_iou(boxes_xyxy, boxes_xyxy)
    for pos, i in enumerate(order):
        if not alive[pos]:
            continue
        keep.append(int(i))
        rest = order[pos + 1:]
        suppress = (iou[i, rest] > iou_threshold) & (classes[rest] == classes[i])
        alive[pos + 1:] &= ~suppress
    return np.asarray(keep, dtype=int)


# ---------------------------------------------------------------------------- the detector


@dataclass(frozen=True)
class Detection:
    """One hole in one image (image pixels, x right / y down, pixel centres at integers)."""

    box_xyxy: np.ndarray
    score: float
    class_name: str
    centroid_xy: np.ndarray | None
    centroid_sigma_px: float | None
    mask: np.ndarray | None = None
    mask_origin_xy: tuple[int, int] = (0, 0)

    def to_json(self) -> dict:
        return {
            "box_xyxy": [round(float(v), 3) for v in self.box_xyxy],
            "score": round(float(self.score), 5),
            "class": self.class_name,
            "centroid_xy": None if self.centroid_xy is None
            else [round(float(v), 4) for v in self.centroid_xy],
            "centroid_sigma_px": None if self.centroid_sigma_px is None
            else round(float(self.centroid_sigma_px), 4),
        }


ORT_OPTIMIZATION_ENV = "PEGHOLE_ORT_OPTIMIZATION"
"""all (default) | extended | basic | disable: ONNX Runtime's graph optimization level. Other
levels fuse other kernels and so round differently: the one switch ONNX Runtime offers to run the
network on other kernels, as another CPU would (its instruction set is chosen by cpuid)."""


def ort_optimization_level():
    import onnxruntime as ort

    levels = {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
              "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
              "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
              "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL}
    name = os.environ.get(ORT_OPTIMIZATION_ENV, "all")
    if name not in levels:
        raise InputError(f"{ORT_OPTIMIZATION_ENV}={name!r}: expected one of {', '.join(levels)}")
    return levels[name]


def load_session(path: Path, threads: int = 2):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort_optimization_level()
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
        raise InputError(f"{path}: cannot load the detector model ({exc})") from None


def resolve_model(model: str | Path) -> Path:
    p = BUILTIN_MODEL if str(model) == "builtin" else Path(model)
    if not p.is_file():
        raise InputError(f"detector model {str(p)!r} does not exist")
    return p


class HoleDetector:
    """``HoleDetector("builtin").detect(gray_u8)`` → list of `Detection`."""

    def __init__(self, model: str | Path = "builtin", score_threshold: float = 0.5,
                 nms_iou: float = 0.45, threads: int = 2, centroids: bool = True,
                 min_box_px: float = 4.0, centre: HoleCentreConfig | None = None):
        self.model_path = resolve_model(model)
        self.session = load_session(self.model_path, threads)
        props = self.session.get_modelmeta().custom_metadata_map
        self.meta = parse_meta(props, str(self.model_path))
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = inp.shape
        if len(shape) != 4:
            raise InputError(f"{self.model_path}: input of rank {len(shape)}, expected NCHW")
        self.channels = int(shape[1]) if isinstance(shape[1], int) else 1
        self.dynamic = not (isinstance(shape[2], int) and isinstance(shape[3], int))
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.score_threshold = score_threshold
        self.nms_iou = nms_iou
        self.centroids = centroids
        self.min_box_px = min_box_px
        self.centre = HoleCentreConfig() if centre is None else centre
        self.last_ms: float = 0.0

    def raw_detect(self, gray: np.ndarray, min_score: float | None = None):
        """Boxes (image px), scores, classes after decode and NMS, without centroids."""
        gray = check_gray(gray, "image")
        thr = self.score_threshold if min_score is None else min_score
        lb = letterbox_geometry(gray.shape, self.meta, self.dynamic)
        net = letterbox_image(gray, lb, self.meta.pad_value).astype(np.float32) * (1.0 / 255.0)
        x = np.broadcast_to(net, (1, self.channels, *net.shape)).copy()
        outs = self.session.run(self.output_names, {self.input_name: x})
        nh = lb.net_size[1]
        boxes, scores, classes = [], [], []
        for raw in outs:
            stride = int(round(nh / raw.shape[2]))
            if stride not in self.meta.anchors:
                raise InputError(f"{self.model_path}: output of stride {stride} has no anchors "
                                 f"(metadata strides {list(self.meta.strides)})")
            b, s, c = decode_head(raw, stride, self.meta.anchors[stride], thr)
            boxes.append(b)
            scores.append(s)
            classes.append(c)
        b = np.concatenate(boxes) if boxes else np.zeros((0, 4))
        s = np.concatenate(scores) if scores else np.zeros(0)
        c = np.concatenate(classes) if classes else np.zeros(0, dtype=int)
        keep = nms(b, s, self.nms_iou, c)
        b = lb.to_image(b[keep]) if len(keep) else np.zeros((0, 4))
        h, w = gray.shape
        b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
        b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
        big = np.minimum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) >= self.min_box_px
        return b[big], s[keep][big], c[keep][big]

    def detect(self, gray: np.ndarray, min_score: float | None = None) -> list[Detection]:
        """Boxes, scores and hole centres (the centres of the rim ellipses,
        `vision.hole_centre`); a box whose rim was measured is the rim's box."""
        from peghole_cli.vision.hole_centre import hole_centre

        t0 = time.perf_counter()
        gray = check_gray(gray, "image")
        boxes, scores, classes = self.raw_detect(gray, min_score)
        dets = []
        for b, s, c in zip(boxes, scores, classes, strict=False):
            cen = hole_centre(gray, b, self.centre) if self.centroids else None
            if cen is not None and cen.n_rim_points > 0:
                # The measured rim ellipse bounds the hole better than the network's regression.
                eb = ellipse_box(cen.ellipse)
                if box_iou(eb, b)[0, 0] > 0.4:
                    b = eb
            dets.append(Detection(
                b, float(s), self.meta.names[int(c)] if int(c) < len(self.meta.names) else str(c),
                None if cen is None else cen.centre_xy,
                None if cen is None else cen.sigma_px,
                None if cen is None else cen.mask,
                (0, 0) if cen is None else cen.origin_xy))
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return dets


def check_gray(img: np.ndarray, name: str) -> np.ndarray:
    """A uint8 (H, W) grey image, or an `InputError` naming ``name``."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
        raise InputError(f"{name}: expected an 8-bit image, got "
                         f"{getattr(img, 'dtype', type(img).__name__)}")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2 or min(img.shape) < 32:
        raise InputError(f"{name}: expected a grey image (H x W, at least 32 x 32), got shape "
                         f"{img.shape}")
    return np.ascontiguousarray(img)


def image_header_size(path: Path) -> tuple[int, int]:
    """(width, height) from an image file's header, without decoding its pixels.

    Pillow's ``Image.open`` is lazy: it parses the header (PNG IHDR, JPEG SOF, TIFF IFD, ...)
    and stops.  OpenCV has no such call: ``cv2.imdecode`` allocates the whole image first.
    """
    import warnings

    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                return int(im.width), int(im.height)
    except Image.DecompressionBombError as exc:
        raise InputError(f"{path}: {_clip(exc)} (its header declares far more pixels than "
                         "limits.image_max_pixels)") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError) as exc:
        # Pillow raises SyntaxError for some malformed headers.
        raise InputError(f"{path}: not an image whose size can be read from its header "
                         f"(PNG, JPEG, TIFF, BMP, PGM, WebP): {_clip(exc)}") from None


def _clip(exc: BaseException, limit: int = 120) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_image_file(path: Path, max_pixels: int | None = None, max_side_px: int | None = None,
                     max_file_bytes: int | None = None) -> tuple[int, int]:
    """(width, height) of an image file within the limits, from its header; else `InputError`.

    The limits (defaults: the config's ``limits`` section) are checked on the file size and on
    the dimensions in the header, before anything is decoded: a 400 KB PNG can declare 20000 x
    20000 pixels.
    """
    from peghole_cli.config import LimitsConfig

    d = LimitsConfig.model_validate({})
    max_pixels = d.image_max_pixels if max_pixels is None else max_pixels
    max_side_px = d.image_max_side_px if max_side_px is None else max_side_px
    max_file_bytes = d.image_max_file_bytes if max_file_bytes is None else max_file_bytes
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file" if not path.exists() else
                         f"{path}: not a regular file")
    size = path.stat().st_size
    if size > max_file_bytes:
        raise InputError(f"{path}: {size} bytes, more than the limit of {max_file_bytes} "
                         "(limits.image_max_file_bytes)")
    w, h = image_header_size(path)
    if max(w, h) > max_side_px:
        raise InputError(f"{path}: {w} x {h} px, a side longer than {max_side_px} px "
                         "(limits.image_max_side_px)")
    if w * h > max_pixels:
        raise InputError(f"{path}: {w} x {h} px = {w * h / 1e6:.1f} Mpx, more than "
                         f"{max_pixels / 1e6:.1f} Mpx (limits.image_max_pixels)")
    return w, h


def read_image(path: Path, max_pixels: int | None = None, max_side_px: int | None = None,
               max_file_bytes: int | None = None) -> np.ndarray:
    """Read an image file as uint8 grey, or raise `InputError` naming the file; the limits of
    `check_image_file` are checked first."""
    from peghole_cli.config import LimitsConfig

    path = Path(path)
    check_image_file(path, max_pixels, max_side_px, max_file_bytes)
    if max_pixels is None:
        max_pixels = LimitsConfig.model_validate({}).image_max_pixels
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError(f"{path}: not an image (OpenCV cannot decode it)")
    if img.shape[0] * (img.shape[1] if img.ndim > 1 else 1) > max_pixels:
        # A header that lied (a multi-frame file, say): still bounded by what was decoded.
        raise InputError(f"{path}: decodes to {img.shape}, more than the image limits")
    if img.dtype == np.uint16:
        raise InputError(f"{path}: 16-bit image; the detector takes 8-bit (Y8) IR images")
    return check_gray(img, str(path))
