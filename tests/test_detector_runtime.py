"""The detector runtime against a tiny hand-built ONNX model whose outputs are known.

The model (onnx.helper) ignores its 64 x 64 input (a zero-weight 1x1 conv) and adds constant head
tensors, so decode, letterbox inversion and NMS can be checked against numbers worked out here.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from peghole_cli.errors import InputError
from peghole_cli.vision.detector import (
    HoleDetector,
    ModelMeta,
    box_iou,
    decode_head,
    nms,
    parse_meta,
)

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

NEG = -20.0
ANCHORS = {16: np.array([[10.0, 10.0], [12.0, 12.0]]), 32: np.array([[40.0, 40.0], [30.0, 30.0]])}


def _head(grid: int) -> np.ndarray:
    t = np.zeros((2, 6, grid, grid), dtype=np.float32)  # 2 anchors x (tx ty tw th obj cls)
    t[:, 4] = NEG
    return t


def head_tensors() -> dict[int, np.ndarray]:
    h16, h32 = _head(4), _head(2)
    # A: stride 16, anchor 0, cell (x=1, y=2): centre (24, 40), w = 10 e^ln2 = 20, h = 10.
    h16[0, :, 2, 1] = [0.0, 0.0, np.log(2.0), 0.0, 3.0, 5.0]
    # A': same cell, anchor 1 (12 x 12), lower score, IoU with A = 120 / 224 > 0.45 → suppressed.
    h16[1, :, 2, 1] = [0.0, 0.0, 0.0, 0.0, 1.0, 5.0]
    # B: stride 32, anchor 0, cell (x=1, y=0): centre (48, 16), 40 e^-1 square.
    h32[0, :, 0, 1] = [0.0, 0.0, -1.0, -1.0, 2.0, 5.0]
    # C: below any sensible threshold (score σ(-3) σ(5) ≈ 0.047).
    h32[1, :, 1, 0] = [0.0, 0.0, 0.0, 0.0, -3.0, 5.0]
    return {16: h16.reshape(1, 12, 4, 4), 32: h32.reshape(1, 12, 2, 2)}


def tiny_model(path, meta: ModelMeta):
    heads = head_tensors()
    nodes, inits = [], []
    for s, t in heads.items():
        g = t.shape[2]
        inits += [numpy_helper.from_array(np.zeros((12, 1, 1, 1), np.float32), f"w{s}"),
                  numpy_helper.from_array(t, f"c{s}")]
        nodes += [helper.make_node("MaxPool", ["images"], [f"p{s}"], kernel_shape=[s, s],
                                   strides=[s, s]),
                  helper.make_node("Conv", [f"p{s}", f"w{s}"], [f"z{s}"]),
                  helper.make_node("Add", [f"z{s}", f"c{s}"], [f"out{s}"])]
        assert g == 64 // s
    graph = helper.make_graph(
        nodes, "tiny", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 1, 64, 64])],
        [helper.make_tensor_value_info(f"out{s}", TensorProto.FLOAT, list(heads[s].shape))
         for s in (16, 32)],
        inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    helper.set_model_props(m, meta.to_props())
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path


def sig(x):
    return 1.0 / (1.0 + np.exp(-x))


@pytest.fixture(scope="module")
def meta():
    return ModelMeta((64, 64), (16, 32), ANCHORS, ("hole",), "abc123", "center", None, 114,
                     extra={"note": "hand-built"})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, meta):
    return tiny_model(tmp_path_factory.mktemp("m") / "tiny.onnx", meta)


def test_decode_head_gives_the_hand_computed_boxes():
    boxes, scores, cls = decode_head(head_tensors()[16], 16, ANCHORS[16], min_score=0.1)
    order = np.argsort(-scores)
    np.testing.assert_allclose(boxes[order], [[14, 35, 34, 45], [18, 34, 30, 46]], atol=1e-9)
    np.testing.assert_allclose(scores[order], [sig(3) * sig(5), sig(1) * sig(5)], rtol=1e-6)
    assert cls.tolist() == [0, 0]


def test_nms_suppresses_the_overlapping_lower_score_box():
    b = np.array([[14, 35, 34, 45], [18, 34, 30, 46], [0, 0, 5, 5]], float)
    assert box_iou(b[:1], b[1:2])[0, 0] == pytest.approx(120 / 224)
    assert nms(b, np.array([0.9, 0.6, 0.5]), 0.45).tolist() == [0, 2]
    assert nms(b, np.array([0.9, 0.6, 0.5]), 0.6).tolist() == [0, 1, 2]
    # Different classes never suppress each other.
    assert nms(b, np.array([0.9, 0.6, 0.5]), 0.45, np.array([0, 1, 0])).tolist() == [0, 1, 2]


def test_onnx_metadata_round_trip(tiny, meta):
    import onnxruntime as ort

    props = ort.InferenceSession(str(tiny)).get_modelmeta().custom_metadata_map
    back = parse_meta(props)
    assert back.input_size == (64, 64) and back.strides == (16, 32)
    assert back.names == ("hole",) and back.dataset_sha256 == "abc123"
    assert back.extra == {"note": "hand-built"} and back.image_scale is None
    for s in (16, 32):
        np.testing.assert_array_equal(back.anchors[s], ANCHORS[s])
    assert json.loads(props["anchors"])["32"] == [[40.0, 40.0], [30.0, 30.0]]
    assert parse_meta(back.to_props()).to_props() == back.to_props()


def test_detector_decodes_letterboxes_and_suppresses(tiny):
    det = HoleDetector(tiny, score_threshold=0.3, nms_iou=0.45, centroids=False)
    assert not det.dynamic
    # 128 x 96 → scale 0.5 → 64 x 48, centred: 8 px of padding above and below.
    img = np.full((96, 128), 200, np.uint8)
    boxes, scores, _ = det.raw_detect(img)
    np.testing.assert_allclose(scores, [sig(3) * sig(5), sig(2) * sig(5)], rtol=1e-6)
    w = 40 * np.exp(-1.0)
    expect = np.array([[14, 35 - 8, 34, 45 - 8],
                       [48 - w / 2, 16 - w / 2 - 8, 48 + w / 2, 16 + w / 2 - 8]]) / 0.5
    expect = np.clip(expect, 0, [128, 96, 128, 96])
    np.testing.assert_allclose(boxes, expect, atol=1e-4)
    # A lower threshold lets C through: centre (16, 48) → image (32, 80), 30 x 30 → 60 x 60.
    boxes, scores, _ = det.raw_detect(img, min_score=0.01)
    assert len(boxes) == 3
    np.testing.assert_allclose(boxes[2], np.clip([2, 50, 62, 110], 0, [128, 96, 128, 96]),
                               atol=1e-4)


def test_model_without_detector_metadata_is_a_clear_error(tmp_path):
    m = helper.make_model(helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])], "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, 8, 8])]),
        opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(tmp_path / "plain.onnx"))
    with pytest.raises(InputError, match="plain.onnx.*not a peghole detector"):
        HoleDetector(tmp_path / "plain.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(InputError, match="junk.onnx"):
        HoleDetector(tmp_path / "junk.onnx")
