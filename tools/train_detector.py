"""Train the hole detector: a narrow YOLOv3-tiny on the rendered dataset; export to ONNX.

    .venv/bin/pip install torch==2.13.0       # the `train` extra (CPU build)
    .venv/bin/python tools/train_detector.py --data datasets/holes --minutes 35

Network: the YOLOv3-tiny topology (Redmon & Farhadi 2018, darknet ``yolov3-tiny.cfg``: six
conv+maxpool stages, a stride-32 head and an upsampled stride-16 head concatenated with the
stride-16 features) with every channel count times ``--width`` (0.25: 4-8-16-32-64-128-256 ...),
one grey input channel, BN + leaky ReLU.  Input: the image resized by ``--image-scale`` (0.5: a
640 x 480 frame → 320 x 240, padded to 320 x 256; a 1280 x 720 frame → 640 x 384); the exported
model takes any height/width that is a multiple of 32.

Loss: YOLOv3's — each true box is assigned to the anchor (of all heads) with the best shape IoU, at
the cell holding its centre; BCE on σ(tx), σ(ty), squared error on tw, th scaled by (2 - w h),
BCE objectness with predictions overlapping a true box by IoU > 0.5 ignored as negatives, BCE
class.  Anchors: k-means (1 - IoU distance) on the training boxes, 3 per head.

Export: a hand-built ONNX graph (opset 17, BN folded into the convolutions) whose
``metadata_props`` carry input size, image scale, anchors, strides, class names and the dataset
hash (see `peghole_cli.vision.detector`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole_cli.vision.detector import (  # noqa: E402
    ModelMeta,
    letterbox_geometry,
    letterbox_image,
)

STRIDES = (16, 32)
VGA = (640, 480)  # the camera frame (w, h) whose network size goes into ``input_size``
CROP = (256, 192)  # training crop in network px (w, h): fully convolutional, so crops suffice


# ---------------------------------------------------------------------------- anchors


def vga_input_size(image_scale: float) -> tuple[int, int]:
    """Network input (w, h) of a 640 x 480 frame at ``image_scale``, padded to a multiple of 32."""
    m = max(STRIDES)
    w, h = (int(math.ceil(round(v * image_scale) / m) * m) for v in VGA)
    return w, h


def anchor_rescale(init_scale: float | None, new_scale: float) -> float:
    """Factor for a warm start's anchors (network px) when the image scale changes.

    A model without a recorded scale (an old checkpoint) is taken to have been trained at 0.5,
    the scale of every model this script wrote before the scale was recorded.
    """
    return float(new_scale) / float(0.5 if init_scale is None else init_scale)



def kmeans_anchors(wh: np.ndarray, k: int = 6, iters: int = 100, seed: int = 0) -> np.ndarray:
    """k-means of box shapes with distance 1 - IoU (YOLOv2/v3); (k, 2), by increasing area."""
    rng = np.random.default_rng(seed)
    wh = np.asarray(wh, dtype=np.float64)
    cent = wh[rng.choice(len(wh), k, replace=False)]
    for _ in range(iters):
        inter = (np.minimum(wh[:, None, 0], cent[None, :, 0])
                 * np.minimum(wh[:, None, 1], cent[None, :, 1]))
        iou = inter / (wh.prod(1)[:, None] + cent.prod(1)[None, :] - inter)
        a = iou.argmax(1)
        new = np.array([np.median(wh[a == j], axis=0) if np.any(a == j) else cent[j]
                        for j in range(k)])
        if np.allclose(new, cent):
            break
        cent = new
    return cent[np.argsort(cent.prod(1))]


# ---------------------------------------------------------------------------- data


def load_split(data: Path, split: str, meta: ModelMeta):
    """Letterboxed uint8 images and their boxes (network px): positives and ignore regions."""
    index = json.loads((data / split / "index.json").read_text())
    imgs, pos, ign = [], [], []
    for rec in index["images"]:
        g = cv2.imread(str(data / split / rec["file"]), cv2.IMREAD_GRAYSCALE)
        if g is None:
            raise SystemExit(f"{data / split / rec['file']}: cannot read the image")
        lb = letterbox_geometry(g.shape, meta, dynamic=True)
        imgs.append(letterbox_image(g, lb, meta.pad_value))
        p: list[np.ndarray] = []
        q: list[np.ndarray] = []
        for h in rec["holes"]:
            b = np.asarray(h["box_xyxy"], dtype=np.float64) + 0.5
            b = b * lb.scale + [lb.pad_x, lb.pad_y, lb.pad_x, lb.pad_y]
            (p if h["status"] in ("full", "truncated") else q).append(b)
        pos.append(np.array(p).reshape(-1, 4))
        ign.append(np.array(q).reshape(-1, 4))
    return imgs, pos, ign, index


def sample_batch(imgs, pos, ign, idx, rng, meta: ModelMeta):
    """Random CROP-sized crops of the letterboxed frames, flips and gain; boxes follow."""
    cw, ch = CROP
    xb = np.full((len(idx), 1, ch, cw), meta.pad_value, dtype=np.float32)
    boxes, ignores = [], []
    for j, i in enumerate(idx):
        im = imgs[i]
        h, w = im.shape
        ox = rng.integers(0, w - cw + 1) if w > cw else 0
        oy = rng.integers(0, h - ch + 1) if h > ch else 0
        crop = im[oy:oy + ch, ox:ox + cw].astype(np.float32)
        b = pos[i] - [ox, oy, ox, oy]
        q = ign[i] - [ox, oy, ox, oy]
        bc = np.clip(b, 0, [cw, ch, cw, ch])
        area = np.prod(np.clip(b[:, 2:] - b[:, :2], 1e-6, None), 1)
        frac = np.prod(np.clip(bc[:, 2:] - bc[:, :2], 0, None), 1) / area
        q = np.concatenate([np.clip(q, 0, [cw, ch, cw, ch]), bc[(frac > 0.05) & (frac < 0.5)]])
        b = bc[frac >= 0.5]
        if rng.uniform() < 0.5:
            crop = crop[:, ::-1]
            b = np.column_stack([cw - b[:, 2], b[:, 1], cw - b[:, 0], b[:, 3]])
            q = np.column_stack([cw - q[:, 2], q[:, 1], cw - q[:, 0], q[:, 3]])
        if rng.uniform() < 0.5:
            crop = crop[::-1, :]
            b = np.column_stack([b[:, 0], ch - b[:, 3], b[:, 2], ch - b[:, 1]])
            q = np.column_stack([q[:, 0], ch - q[:, 3], q[:, 2], ch - q[:, 1]])
        gain = rng.uniform(0.75, 1.3)
        crop = np.clip(crop * gain + rng.normal(0, 1.0, crop.shape), 0, 255)
        xb[j, 0, :crop.shape[0], :crop.shape[1]] = crop
        boxes.append(b.reshape(-1, 4))
        ignores.append(q.reshape(-1, 4))
    return xb / 255.0, boxes, ignores


# ---------------------------------------------------------------------------- network


def channels(width: float) -> dict[str, int]:
    c = lambda n: max(4, int(round(n * width)))  # noqa: E731
    return {"c0": c(16), "c1": c(32), "c2": c(64), "c3": c(128), "c4": c(256), "c5": c(512),
            "c6": c(1024), "c7": c(256), "c8": c(512), "c9": c(128), "c10": c(256)}


def build_torch_model(width: float, n_anchors: int = 3, n_classes: int = 1):
    import torch
    from torch import nn

    def cbl(i, o, k):
        return nn.Sequential(nn.Conv2d(i, o, k, 1, k // 2, bias=False), nn.BatchNorm2d(o),
                             nn.LeakyReLU(0.1))

    ch = channels(width)
    no = n_anchors * (5 + n_classes)

    class YoloV3Tiny(nn.Module):
        def __init__(self):
            super().__init__()
            self.b0 = cbl(1, ch["c0"], 3)
            self.b1 = cbl(ch["c0"], ch["c1"], 3)
            self.b2 = cbl(ch["c1"], ch["c2"], 3)
            self.b3 = cbl(ch["c2"], ch["c3"], 3)
            self.b4 = cbl(ch["c3"], ch["c4"], 3)  # stride 16 features (route)
            self.b5 = cbl(ch["c4"], ch["c5"], 3)
            self.b6 = cbl(ch["c5"], ch["c6"], 3)
            self.b7 = cbl(ch["c6"], ch["c7"], 1)  # route to the stride-16 branch
            self.b8 = cbl(ch["c7"], ch["c8"], 3)
            self.h32 = nn.Conv2d(ch["c8"], no, 1)
            self.b9 = cbl(ch["c7"], ch["c9"], 1)
            self.b10 = cbl(ch["c9"] + ch["c4"], ch["c10"], 3)
            self.h16 = nn.Conv2d(ch["c10"], no, 1)
            self.pool = nn.MaxPool2d(2, 2)

        def forward(self, x):
            p = self.pool
            x = p(self.b0(x))
            x = p(self.b1(x))
            x = p(self.b2(x))
            x = p(self.b3(x))
            f16 = self.b4(x)
            x = p(f16)
            x = self.b5(x)
            x = nn.functional.max_pool2d(nn.functional.pad(x, (0, 1, 0, 1), mode="replicate"), 2, 1)
            x = self.b7(self.b6(x))
            out32 = self.h32(self.b8(x))
            u = nn.functional.interpolate(self.b9(x), scale_factor=2, mode="nearest")
            out16 = self.h16(self.b10(torch.cat([u, f16], 1)))
            return out16, out32

    m = YoloV3Tiny()
    # Objectness bias: start at a prior of 1 % positives (focal-loss paper trick, stabler start).
    for h in (m.h16, m.h32):
        with torch.no_grad():
            b = h.bias.view(n_anchors, 5 + n_classes)
            b[:, 4] = -4.6
    return m


# ---------------------------------------------------------------------------- loss


def yolo_loss(outs, boxes, ignores, anchors: dict[int, np.ndarray], ignore_iou: float = 0.5):
    """The YOLOv3 loss of a batch; ``outs`` = (stride-16, stride-32) raw heads."""
    import torch
    import torch.nn.functional as F

    dev = outs[0].device
    all_anchors = np.concatenate([anchors[s] for s in STRIDES])
    head_of = np.repeat(np.arange(len(STRIDES)), [len(anchors[s]) for s in STRIDES])
    bsz = outs[0].shape[0]
    total = {"xy": 0.0, "wh": 0.0, "obj": 0.0, "noobj": 0.0, "cls": 0.0}
    for hi, (raw, s) in enumerate(zip(outs, STRIDES)):
        na = len(anchors[s])
        _, c, gh, gw = raw.shape
        p = raw.view(bsz, na, c // na, gh, gw).permute(0, 1, 3, 4, 2)  # b a y x (5+k)
        anc = torch.tensor(anchors[s], dtype=torch.float32, device=dev)
        gy, gx = torch.meshgrid(torch.arange(gh, device=dev), torch.arange(gw, device=dev),
                                indexing="ij")
        with torch.no_grad():
            pcx = (torch.sigmoid(p[..., 0]) + gx) * s
            pcy = (torch.sigmoid(p[..., 1]) + gy) * s
            pw = torch.exp(p[..., 2].clamp(-8, 8)) * anc[:, 0].view(1, na, 1, 1)
            ph = torch.exp(p[..., 3].clamp(-8, 8)) * anc[:, 1].view(1, na, 1, 1)
            pred = torch.stack([pcx - pw / 2, pcy - ph / 2, pcx + pw / 2, pcy + ph / 2], -1)
        noobj = torch.ones(bsz, na, gh, gw, dtype=torch.bool, device=dev)
        obj_t = torch.zeros(bsz, na, gh, gw, device=dev)
        sel_b: list[int] = []
        sel_a: list[int] = []
        sel_y: list[int] = []
        sel_x: list[int] = []
        t_xy, t_wh, w_box = [], [], []
        for b in range(bsz):
            gt = boxes[b]
            for region, thr in ((gt, ignore_iou), (ignores[b], 0.3)):
                if len(region):
                    iou = box_iou_t(pred[b].reshape(-1, 4),
                                    torch.tensor(region, dtype=torch.float32, device=dev))
                    noobj[b] &= ~(iou.max(1).values > thr).view(na, gh, gw)
            if not len(gt):
                continue
            wh = gt[:, 2:] - gt[:, :2]
            ctr = (gt[:, :2] + gt[:, 2:]) / 2
            inter = (np.minimum(wh[:, None, 0], all_anchors[None, :, 0])
                     * np.minimum(wh[:, None, 1], all_anchors[None, :, 1]))
            shape_iou = inter / (wh.prod(1)[:, None] + all_anchors.prod(1)[None, :] - inter)
            best = shape_iou.argmax(1)
            for g in range(len(gt)):
                if head_of[best[g]] != hi:
                    continue
                a = best[g] - sum(len(anchors[t]) for t in STRIDES[:hi])
                cx, cy = ctr[g] / s
                ix, iy = min(int(cx), gw - 1), min(int(cy), gh - 1)
                for lst, v in ((sel_b, b), (sel_a, a), (sel_y, iy), (sel_x, ix)):
                    lst.append(v)
                t_xy.append((cx - ix, cy - iy))
                t_wh.append(np.log(np.maximum(wh[g], 1e-3) / anchors[s][a]))
                w_box.append(2.0 - wh[g].prod() / (gw * gh * s * s))
        if sel_b:
            ib = torch.tensor(sel_b, device=dev)
            ia = torch.tensor(sel_a, device=dev)
            iy = torch.tensor(sel_y, device=dev)
            ix = torch.tensor(sel_x, device=dev)
            pp = p[ib, ia, iy, ix]
            wt = torch.tensor(w_box, dtype=torch.float32, device=dev)
            txy = torch.tensor(np.array(t_xy), dtype=torch.float32, device=dev)
            twh = torch.tensor(np.array(t_wh), dtype=torch.float32, device=dev)
            total["xy"] = total["xy"] + (wt[:, None] * F.binary_cross_entropy_with_logits(
                pp[:, :2], txy, reduction="none")).sum()
            total["wh"] = total["wh"] + (wt[:, None] * (pp[:, 2:4] - twh) ** 2).sum()
            obj_t[ib, ia, iy, ix] = 1.0
            noobj[ib, ia, iy, ix] = False
            total["cls"] = total["cls"] + F.binary_cross_entropy_with_logits(
                pp[:, 5:], torch.ones_like(pp[:, 5:]), reduction="sum")
            total["obj"] = total["obj"] + F.binary_cross_entropy_with_logits(
                pp[:, 4], torch.ones_like(pp[:, 4]), reduction="sum")
        total["noobj"] = total["noobj"] + F.binary_cross_entropy_with_logits(
            p[..., 4][noobj], obj_t[noobj], reduction="sum")
    parts = {k: v / bsz for k, v in total.items()}
    loss = 2.0 * parts["xy"] + 2.0 * parts["wh"] + parts["obj"] + parts["noobj"] + parts["cls"]
    return loss, {k: float(v.detach()) if hasattr(v, "detach") else float(v)
                  for k, v in parts.items()}


def box_iou_t(a, b):
    import torch

    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(2)
    aa = (a[:, 2:] - a[:, :2]).prod(1)
    ab = (b[:, 2:] - b[:, :2]).prod(1)
    return inter / (aa[:, None] + ab[None, :] - inter).clamp(min=1e-9)


# ---------------------------------------------------------------------------- ONNX export


def _fold(seq) -> tuple[np.ndarray, np.ndarray]:
    """Conv (no bias) + BN → conv weight and bias."""
    conv, bn = seq[0], seq[1]
    w = conv.weight.detach().double().numpy()
    g = bn.weight.detach().double().numpy()
    beta = bn.bias.detach().double().numpy()
    mu = bn.running_mean.detach().double().numpy()
    var = bn.running_var.detach().double().numpy()
    k = g / np.sqrt(var + bn.eps)
    return (w * k[:, None, None, None]).astype(np.float32), (beta - mu * k).astype(np.float32)


def export_onnx(model, meta: ModelMeta, path: Path) -> None:
    """Write the trained network as an ONNX graph (opset 17) with the detector metadata."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits = [], []

    def conv(x, name, w, b, act=True):
        inits.extend([numpy_helper.from_array(w, f"{name}.w"),
                      numpy_helper.from_array(b, f"{name}.b")])
        k = w.shape[2]
        nodes.append(helper.make_node("Conv", [x, f"{name}.w", f"{name}.b"], [f"{name}.c"],
                                      kernel_shape=[k, k], pads=[k // 2] * 4, strides=[1, 1]))
        if not act:
            return f"{name}.c"
        nodes.append(helper.make_node("LeakyRelu", [f"{name}.c"], [f"{name}.y"], alpha=0.1))
        return f"{name}.y"

    def cbl(x, name):
        return conv(x, name, *_fold(getattr(model, name)))

    def pool(x, name):
        nodes.append(helper.make_node("MaxPool", [x], [name], kernel_shape=[2, 2], strides=[2, 2]))
        return name

    def head(x, name):
        m = getattr(model, name)
        return conv(x, name, m.weight.detach().numpy().astype(np.float32),
                    m.bias.detach().numpy().astype(np.float32), act=False)

    x = pool(cbl("images", "b0"), "p0")
    x = pool(cbl(x, "b1"), "p1")
    x = pool(cbl(x, "b2"), "p2")
    x = pool(cbl(x, "b3"), "p3")
    f16 = cbl(x, "b4")
    x = cbl(pool(f16, "p4"), "b5")
    # darknet's size-2 stride-1 maxpool: pad one row/column at the end (edge values), then pool
    inits.append(numpy_helper.from_array(np.array([0, 0, 0, 0, 0, 0, 1, 1], dtype=np.int64),
                                         "pad5"))
    nodes.append(helper.make_node("Pad", [x, "pad5"], ["p5pad"], mode="edge"))
    nodes.append(helper.make_node("MaxPool", ["p5pad"], ["p5"], kernel_shape=[2, 2],
                                  strides=[1, 1]))
    x = cbl(cbl("p5", "b6"), "b7")
    out32 = head(cbl(x, "b8"), "h32")
    u = cbl(x, "b9")
    inits.append(numpy_helper.from_array(np.array([1, 1, 2, 2], dtype=np.float32), "up_scales"))
    nodes.append(helper.make_node("Resize", [u, "", "up_scales"], ["up"], mode="nearest",
                                  coordinate_transformation_mode="asymmetric",
                                  nearest_mode="floor"))
    nodes.append(helper.make_node("Concat", ["up", f16], ["cat"], axis=1))
    out16 = head(cbl("cat", "b10"), "h16")
    nodes.append(helper.make_node("Identity", [out16], ["out_stride16"]))
    nodes.append(helper.make_node("Identity", [out32], ["out_stride32"]))
    no = model.h16.out_channels
    graph = helper.make_graph(
        nodes, "yolov3_tiny_holes",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 1, "height", "width"])],
        [helper.make_tensor_value_info("out_stride16", TensorProto.FLOAT, [1, no, "h16", "w16"]),
         helper.make_tensor_value_info("out_stride32", TensorProto.FLOAT, [1, no, "h32", "w32"])],
        inits)
    om = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                           producer_name="peghole tools/train_detector.py")
    om.ir_version = 8
    helper.set_model_props(om, meta.to_props())
    onnx.checker.check_model(om)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(om, str(path))


# ---------------------------------------------------------------------------- warm start

CBL_NAMES = ("b0", "b1", "b2", "b3", "b4", "b5", "b6", "b7", "b8", "b9", "b10")


def infer_width(init: Path) -> float:
    """The channel multiplier of a model written by `export_onnx` (from its first conv)."""
    import onnx
    from onnx import numpy_helper

    inits = {t.name: t for t in onnx.load(str(init)).graph.initializer}
    c0 = numpy_helper.to_array(inits["b0.w"]).shape[0]
    return c0 / 16.0


def init_from_onnx(model, path: Path, calib_x=None) -> None:
    """Rebuild the torch model from an ONNX file written by `export_onnx` (BN folded).

    The folded conv weight W and bias b go into conv (no bias) + BN.  If ``calib_x`` (a batch)
    is given, the BN running statistics are set to the measured per-channel mean/variance of
    W x and gamma = sqrt(var + eps), beta = mean + b: the eval-mode function is exactly the ONNX
    one and the first training-mode batches (batch statistics ≈ those) change it little.
    """
    import onnx
    import torch
    from onnx import numpy_helper

    inits = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}
    with torch.no_grad():
        for name in CBL_NAMES:
            conv, bn = getattr(model, name)[0], getattr(model, name)[1]
            w, b = inits[f"{name}.w"], inits[f"{name}.b"]
            if tuple(conv.weight.shape) != w.shape:
                raise SystemExit(f"--init {path}: {name} has shape {w.shape}, the model "
                                 f"{tuple(conv.weight.shape)} (wrong --width?)")
            conv.weight.copy_(torch.from_numpy(w))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(b))
        for name in ("h16", "h32"):
            h = getattr(model, name)
            h.weight.copy_(torch.from_numpy(inits[f"{name}.w"]))
            h.bias.copy_(torch.from_numpy(inits[f"{name}.b"]))
        if calib_x is None:
            return
        stats, hooks = {}, []
        for name in CBL_NAMES:
            def hook(_m, _i, out, name=name):
                o = out.double()
                stats[name] = (o.mean((0, 2, 3)), o.var((0, 2, 3), unbiased=False))
            hooks.append(getattr(model, name)[0].register_forward_hook(hook))
        model.eval()
        model(calib_x)
        for h in hooks:
            h.remove()
        for name in CBL_NAMES:
            bn = getattr(model, name)[1]
            mu, var = stats[name]
            bn.running_mean.copy_(mu.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_(torch.sqrt(var + bn.eps).float())
            bn.bias.add_(mu.float())


def load_init(model, init: Path, calib_x):
    """``--init``: a .pt state dict (``--save-pt``) or an ONNX model from `export_onnx`."""
    import torch

    if init.suffix == ".pt":
        ck = torch.load(str(init), map_location="cpu")
        model.load_state_dict(ck["model"])
    else:
        init_from_onnx(model, init, calib_x)


# ---------------------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT / "datasets" / "holes")
    ap.add_argument("--out", type=Path,
                    default=ROOT / "peghole_cli/assets/detector/hole_detector.onnx")
    ap.add_argument("--width", type=float, default=0.25, help="Channel multiplier of YOLOv3-tiny.")
    ap.add_argument("--image-scale", type=float, default=0.5, help="Network px per image px.")
    ap.add_argument("--minutes", type=float, default=35.0, help="Wall-clock training budget.")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init", type=Path, default=None,
                    help="Warm start: a .pt checkpoint (--save-pt) or an ONNX model written by "
                         "this script (weights rebuilt from its initializers; its anchors are "
                         "kept).")
    ap.add_argument("--save-pt", type=Path, default=None,
                    help="Also write a torch checkpoint (state dict + anchors) here.")
    ap.add_argument("--warmup", type=int, default=50, help="Linear lr warm-up steps.")
    ap.add_argument("--tilt-weight", type=float, default=1.0,
                    help="Sampling weight of training images holding a labelled hole tilted "
                         ">= --tilt-deg (grazing views are where the misses are); 1 = uniform.")
    ap.add_argument("--tilt-deg", type=float, default=55.0)
    a = ap.parse_args(argv)

    import torch

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    # The dataset hash covers what the network saw: the training index (it holds every image's
    # sha256 and every label).
    ds = {"sha256": hashlib.sha256((a.data / "train" / "index.json").read_bytes()).hexdigest()}
    net_vga = vga_input_size(a.image_scale)
    meta0 = ModelMeta(net_vga, STRIDES, {s: np.ones((3, 2)) for s in STRIDES}, ("hole",),
                      ds["sha256"], "center", a.image_scale, 114)
    t_load = time.perf_counter()
    imgs, pos, ign, index = load_split(a.data, "train", meta0)
    wh = np.concatenate([p[:, 2:] - p[:, :2] for p in pos])
    if a.init is not None and a.init.suffix != ".pt":
        from peghole_cli.vision.detector import load_session, parse_meta

        init_meta = parse_meta(load_session(a.init, 1).get_modelmeta().custom_metadata_map,
                               str(a.init))
        # Anchors are in network px: a changed --image-scale scales them with the boxes.
        k = anchor_rescale(init_meta.image_scale, a.image_scale)
        anchors = {s: k * np.asarray(init_meta.anchors[s], dtype=np.float64) for s in STRIDES}
        if k != 1.0:
            print(f"--init {a.init}: image scale {init_meta.image_scale} -> {a.image_scale}, "
                  f"anchors x {k:.4g}", flush=True)
        anchors_all = np.concatenate([anchors[s] for s in STRIDES])
        a.width = infer_width(a.init)
    elif a.init is not None:
        import torch as _t

        ck = _t.load(str(a.init), map_location="cpu")
        k = anchor_rescale(ck.get("image_scale"), a.image_scale)
        anchors = {int(s): k * np.asarray(v, dtype=np.float64) for s, v in ck["anchors"].items()}
        anchors_all = np.concatenate([anchors[s] for s in STRIDES])
        a.width = float(ck["width"])
    else:
        anchors_all = kmeans_anchors(wh, 6)
        anchors = {16: anchors_all[:3], 32: anchors_all[3:]}
    seen = ("full", "truncated")
    tilt = np.array([max([h["tilt_deg"] for h in r["holes"] if h["status"] in seen],
                         default=0.0) for r in index["images"]])
    weights = np.where(tilt >= a.tilt_deg, a.tilt_weight, 1.0)
    weights = weights / weights.sum()
    meta = ModelMeta(net_vga, STRIDES, anchors, ("hole",), ds["sha256"], "center",
                     a.image_scale, 114,
                     extra={"network": f"yolov3-tiny width {a.width}, 1 grey channel",
                            "train_images": str(len(imgs))})
    print(f"loaded {len(imgs)} images ({len(wh)} boxes) in {time.perf_counter() - t_load:.0f} s; "
          f"anchors (network px) {np.round(anchors_all, 1).tolist()}", flush=True)

    model = build_torch_model(a.width)
    init_note = ""
    if a.init is not None:
        calib_idx = rng.choice(len(imgs), 64, replace=False)
        calib_x, _, _ = sample_batch(imgs, pos, ign, calib_idx, np.random.default_rng(a.seed + 1),
                                     meta)
        load_init(model, a.init, torch.from_numpy(calib_x))
        init_note = f"{a.init.name} sha256 {hashlib.sha256(a.init.read_bytes()).hexdigest()[:16]}"
        print(f"warm start from {a.init} (width {a.width}, anchors kept)", flush=True)
    n_par = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=5e-4)
    budget = a.minutes * 60.0
    t0 = time.perf_counter()
    step, warm = 0, max(1, a.warmup)
    log = []
    # The schedule runs on wall-clock time, not steps: on a shared machine the step time varies.
    while True:
        frac = (time.perf_counter() - t0) / budget
        if frac >= 1.0:
            break
        cosine = 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac))
        lr = a.lr * min(1.0, (step + 1) / warm) * cosine
        for g in opt.param_groups:
            g["lr"] = lr
        idx = rng.choice(len(imgs), a.batch, replace=False, p=weights)
        xb, bx, ig = sample_batch(imgs, pos, ign, idx, rng, meta)
        model.train()
        loss, parts = yolo_loss(model(torch.from_numpy(xb)), bx, ig, anchors)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        step += 1
        if step % 25 == 0:
            log.append({"step": step, "loss": float(loss.detach()), **parts})
            print(f"step {step} ({100 * frac:.0f} %) lr {lr:.2e} loss {float(loss.detach()):.3f} "
                  + " ".join(f"{k} {v:.3f}" for k, v in parts.items())
                  + f"  {time.perf_counter() - t0:.0f} s", flush=True)
    train_s = time.perf_counter() - t0
    model.eval()
    meta.extra.update({"train_seconds": f"{train_s:.0f}", "train_steps": str(step),
                       "batch": str(a.batch), "parameters": str(n_par)})
    if init_note:
        meta.extra["init"] = init_note
    if a.save_pt is not None:
        a.save_pt.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"model": model.state_dict(), "width": a.width, "image_scale": a.image_scale,
                    "anchors": {str(k): v.tolist() for k, v in anchors.items()}}, str(a.save_pt))
    export_onnx(model, meta, a.out)
    report = {"train_seconds": round(train_s, 1), "steps": step, "batch": a.batch,
              "epochs": round(step * a.batch / len(imgs), 2), "width": a.width,
              "image_scale": a.image_scale, "parameters": n_par, "threads": a.threads,
              "anchors": {str(k): v.round(2).tolist() for k, v in anchors.items()},
              "dataset_sha256": ds["sha256"], "train_images": len(imgs), "log": log,
              "init": init_note or None, "lr": a.lr, "warmup_steps": warm,
              "tilt_weight": a.tilt_weight, "tilt_deg": a.tilt_deg,
              "onnx_sha256": hashlib.sha256(a.out.read_bytes()).hexdigest(),
              "onnx_bytes": a.out.stat().st_size}
    (a.out.parent / "training.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"trained {train_s / 60:.1f} min, {step} steps; wrote {a.out} "
          f"({a.out.stat().st_size / 1e3:.0f} kB)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
