"""Merging the point clouds of contiguous views into the first view's master-camera frame
(paper §III-B): DIC between the left images of views k and k+1 over their overlap gives 3-D
correspondences, a rigid transform is solved by robust nonlinear least squares, and the
transforms are chained into view 0's frame.  Merge error = mean +- std distance between
corresponding points after the transform (paper: 0.26 +- 0.18 mm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from peghole_cli.artefacts import PointCloud
from peghole_cli.camera import Camera
from peghole_cli.dic.correlate import correlate


def kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Least-squares rigid 4x4 ``T`` with ``A ~ R B + t`` for (N, 3) point sets, N >= 3."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((B - cb).T @ (A - ca))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = ca - R @ cb
    return T


def rigid_fit(A, B, *, loss: str = "soft_l1", f_scale_m: float = 2e-4) -> np.ndarray:
    """Rigid ``T`` (4x4) with ``A ~ R B + t``: Kabsch start, then robust least squares over the
    rotation vector and translation (scipy ``least_squares`` with ``loss``)."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise ValueError(f"A {A.shape} and B {B.shape} must be equal (N, 3) arrays")
    if len(A) < 3:
        raise ValueError(f"a rigid transform needs at least 3 correspondences, got {len(A)}")
    T0 = kabsch(A, B)
    cb = B.mean(0)
    Bc = B - cb  # centred for a well-conditioned problem

    def resid(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return (Bc @ R.T + x[3:] - A).ravel()

    x0 = np.concatenate([Rotation.from_matrix(T0[:3, :3]).as_rotvec(), T0[:3, :3] @ cb + T0[:3, 3]])
    sol = least_squares(resid, x0, loss=loss, f_scale=f_scale_m, x_scale=1e-3, method="trf")
    R = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = sol.x[3:] - R @ cb
    return T


def interpolate_cloud(cloud: PointCloud, uv: np.ndarray) -> np.ndarray:
    """3-D points of ``cloud`` at left-image pixels ``uv`` by bilinear interpolation over its
    grid (NaN where a corner is invalid or outside)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    gi, gj = cloud.grid_ij[:, 0], cloud.grid_ij[:, 1]
    grid = np.full((gi.max() + 2, gj.max() + 2, 3), np.nan)
    ok = cloud.valid
    grid[gi[ok], gj[ok]] = cloud.xyz[ok]
    # pixel of grid node (0, 0)
    sel = (gi == 0) & (gj == 0)
    if sel.any():
        x0, y0 = cloud.uv_left[sel][0]
    else:
        x0 = np.min(cloud.uv_left[:, 0] - gj * cloud.step)
        y0 = np.min(cloud.uv_left[:, 1] - gi * cloud.step)
    c = (uv[:, 0] - x0) / cloud.step
    r = (uv[:, 1] - y0) / cloud.step
    out = np.full((len(uv), 3), np.nan)
    fin = np.isfinite(c) & np.isfinite(r)
    c0 = np.floor(np.where(fin, c, -1)).astype(int)
    r0 = np.floor(np.where(fin, r, -1)).astype(int)
    inside = fin & (c0 >= 0) & (r0 >= 0) & (c0 < grid.shape[1] - 1) & (r0 < grid.shape[0] - 1)
    c0, r0 = c0[inside], r0[inside]
    fc = (c[inside] - c0)[:, None]
    fr = (r[inside] - r0)[:, None]
    v = (
        grid[r0, c0] * (1 - fc) * (1 - fr)
        + grid[r0, c0 + 1] * fc * (1 - fr)
        + grid[r0 + 1, c0] * (1 - fc) * fr
        + grid[r0 + 1, c0 + 1] * fc * fr
    )
    out[inside] = v
    return out


def overlap_homography(img_a, img_b, *, max_features: int = 4000) -> np.ndarray | None:
    """Coarse image-to-image homography b <- a (SIFT + RANSAC) for the DIC initial guess."""
    sift = cv2.SIFT_create(nfeatures=max_features)  # type: ignore[attr-defined]
    ua = np.clip(img_a, 0, 255).astype(np.uint8)
    ub = np.clip(img_b, 0, 255).astype(np.uint8)
    ka, da = sift.detectAndCompute(ua, None)
    kb, db = sift.detectAndCompute(ub, None)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return None
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in (p for p in matches if len(p) == 2) if m.distance < 0.8 * n.distance]
    if len(good) < 8:
        return None
    pa = np.array([ka[m.queryIdx].pt for m in good], np.float32)
    pb = np.array([kb[m.trainIdx].pt for m in good], np.float32)
    H, inl = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
    if H is None or inl.sum() < 8:
        return None
    return H


def predict_pixels(cloud_a: PointCloud, T_b_a: np.ndarray, camera: Camera) -> np.ndarray:
    """(len(cloud_a), 2) pixels of view b's left image where ``cloud_a``'s points should fall
    when view b's camera is at ``T_b_a`` (``p_b = T_b_a p_a``, e.g. from the robot's flange
    poses and the hand-eye mount); NaN for invalid points and points behind the camera."""
    P = cloud_a.xyz @ np.asarray(T_b_a)[:3, :3].T + np.asarray(T_b_a)[:3, 3]
    out = np.full((len(P), 2), np.nan)
    ok = cloud_a.valid & np.isfinite(P).all(1) & (P[:, 2] > 1e-6)
    if ok.any():
        out[ok] = camera.project(P[ok])
    return out


def _affine_from_prediction(pts: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(N, 6) initial affine parameters: each point's own predicted displacement, and the
    gradients of the least-squares homography through all the predictions (the surface is
    smooth on a subset's scale; the DIC refines them)."""
    H, _ = cv2.findHomography(pts.astype(np.float64), pred.astype(np.float64), 0)
    init = _affine_from_homography(H, pts) if H is not None else np.zeros((len(pts), 6))
    init[:, 0] = pred[:, 0] - pts[:, 0]
    init[:, 3] = pred[:, 1] - pts[:, 1]
    return init


def _affine_from_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 6) affine parameters (u, ux, uy, v, vx, vy) of the homography about each point."""
    x, y = pts[:, 0], pts[:, 1]
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    X = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
    Y = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
    Xx = (H[0, 0] - X * H[2, 0]) / w
    Xy = (H[0, 1] - X * H[2, 1]) / w
    Yx = (H[1, 0] - Y * H[2, 0]) / w
    Yy = (H[1, 1] - Y * H[2, 1]) / w
    return np.column_stack([X - x, Xx - 1.0, Xy, Y - y, Yx, Yy - 1.0])


@dataclass(frozen=True)
class PairRegistration:
    """Rigid registration of view b onto view a: ``p_a = T_a_b @ p_b``.

    Attributes:
      T_a_b: 4x4 transform; distances_m: per-correspondence distance after the transform;
      n_matches: correspondences used; n_tried: view a's points correlated; initial_guess:
      "prediction" (the caller's predicted pixels) or "sift" (an overlap homography).
    """

    T_a_b: np.ndarray
    distances_m: np.ndarray
    n_matches: int
    n_tried: int = 0
    initial_guess: str = "sift"

    @property
    def error_mean_mm(self) -> float:
        return float(np.mean(self.distances_m) * 1e3)

    @property
    def error_std_mm(self) -> float:
        return float(np.std(self.distances_m) * 1e3)


def register_views(
    left_a, cloud_a: PointCloud, left_b, cloud_b: PointCloud, *, subset: int = 21,
    zncc_min: float = 0.9, loss: str = "soft_l1", f_scale_m: float = 2e-4,
    outlier_m: float = 2e-3, homography=None, num_threads=None, predicted_uv=None,
) -> PairRegistration:  # fmt: skip
    """Register view b onto view a by DIC between their left images over the overlap.

    The DIC's initial guess is, in this order: ``predicted_uv`` -- (len(cloud_a), 2) pixels of
    left_b where cloud_a's points are expected (`predict_pixels` with the robot's relative camera
    motion; NaN: unknown); only the points predicted inside left_b (half a subset in) are
    correlated --, else ``homography`` (b <- a), else a SIFT homography of the two images
    (`overlap_homography`, ~2.5 s a pair at 1280 x 720).  Either way the transform is the
    robust rigid fit of the DIC correspondences: the prediction only seeds the search."""
    sel = cloud_a.valid.copy()
    if predicted_uv is not None:
        pred = np.asarray(predicted_uv, float).reshape(-1, 2)
        if len(pred) != len(cloud_a.valid):
            raise ValueError(f"predicted_uv has {len(pred)} rows for {len(cloud_a.valid)} points")
        h, w = np.shape(left_b)[:2]
        m = subset // 2
        with np.errstate(invalid="ignore"):
            sel &= (np.isfinite(pred).all(1) & (pred[:, 0] >= m) & (pred[:, 1] >= m)
                    & (pred[:, 0] <= w - 1 - m) & (pred[:, 1] <= h - 1 - m))
    pts = cloud_a.uv_left[sel]
    if len(pts) < 3:
        raise ValueError("view a has fewer than 3 valid points"
                         + (" predicted inside view b" if predicted_uv is not None else ""))
    init: np.ndarray | None
    if predicted_uv is not None:
        init, guess = _affine_from_prediction(pts, pred[sel]), "prediction"
    else:
        H = overlap_homography(left_a, left_b) if homography is None else homography
        init, guess = (_affine_from_homography(H, pts) if H is not None else None), "sift"
    res = correlate(left_a, left_b, pts, subset=subset, initial=init, zncc_min=zncc_min,
                    num_threads=num_threads)  # fmt: skip
    Xa = cloud_a.xyz[sel]
    Xb = interpolate_cloud(cloud_b, res.points)
    ok = res.valid & np.isfinite(Xb).all(1)
    if ok.sum() < 3:
        raise ValueError(f"views overlap in only {int(ok.sum())} matched points; need >= 3")
    Xa, Xb = Xa[ok], Xb[ok]
    T = rigid_fit(Xa, Xb, loss=loss, f_scale_m=f_scale_m)
    d = np.linalg.norm(Xb @ T[:3, :3].T + T[:3, 3] - Xa, axis=1)
    keep = d < outlier_m  # gross mismatches (e.g. grid interpolation across an edge)
    if keep.sum() >= 3 and not keep.all():
        T = rigid_fit(Xa[keep], Xb[keep], loss=loss, f_scale_m=f_scale_m)
        d = np.linalg.norm(Xb[keep] @ T[:3, :3].T + T[:3, 3] - Xa[keep], axis=1)
    return PairRegistration(T, d, int(len(d)), int(len(pts)), guess)


@dataclass(frozen=True)
class MergeResult:
    """Clouds of all views in view 0's master-camera frame.

    Attributes:
      T_first_view: per view the 4x4 ``T_0_k`` (identity for view 0).
      pairs: the registration of each contiguous pair (k, k+1).
      clouds: the clouds moved into view 0's frame.
    """

    T_first_view: list
    pairs: list
    clouds: list = field(default_factory=list)

    @property
    def error_mean_mm(self) -> float:
        d = np.concatenate([p.distances_m for p in self.pairs]) if self.pairs else np.zeros(1)
        return float(d.mean() * 1e3)

    @property
    def error_std_mm(self) -> float:
        d = np.concatenate([p.distances_m for p in self.pairs]) if self.pairs else np.zeros(1)
        return float(d.std() * 1e3)

    def merged_xyz(self) -> np.ndarray:
        return np.concatenate([c.xyz[c.valid] for c in self.clouds])


def merge_views(lefts, clouds, predicted_uv=None, **kw) -> MergeResult:
    """Chain `register_views` over contiguous views: every cloud into view 0's frame.

    ``predicted_uv``: None, or per pair (k, k+1) view k's points' predicted pixels in view k+1's
    left image (see `register_views`; a None entry: SIFT for that pair)."""
    if len(lefts) != len(clouds) or not clouds:
        raise ValueError(f"need one left image per cloud, got {len(lefts)} and {len(clouds)}")
    if predicted_uv is not None and len(predicted_uv) != len(clouds) - 1:
        raise ValueError(f"need one prediction per pair, got {len(predicted_uv)}")
    T = [np.eye(4)]
    pairs = []
    for k in range(len(clouds) - 1):
        pred = None if predicted_uv is None else predicted_uv[k]
        reg = register_views(lefts[k], clouds[k], lefts[k + 1], clouds[k + 1],
                             predicted_uv=pred, **kw)
        pairs.append(reg)
        T.append(T[-1] @ reg.T_a_b)
    moved = [c.transformed(t) for c, t in zip(clouds, T, strict=False)]
    return MergeResult(T, pairs, moved)
