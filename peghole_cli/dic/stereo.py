"""Stereo DIC reconstruction of one pair: grid on the left (master) image, initial guesses from
OpenCV feature matches filtered by the calibrated epipolar geometry (any rig, parallel or
converging; SGBM on rectified images remains as an option), reliability-guided IC-GN in the
original images with an epipolar check, triangulation (paper §III-B).  Everything is in the
left (master) camera's optical frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from peghole_cli.artefacts import PointCloud
from peghole_cli.camera import Camera, StereoRig
from peghole_cli.dic.bspline import normalise_image, spline_image
from peghole_cli.dic.correlate import Epipolar, correlate, grid_points
from peghole_cli.interfaces import StereoCalibration


def as_rig(calib) -> StereoRig:
    if isinstance(calib, StereoRig):
        return calib
    if isinstance(calib, StereoCalibration):
        return StereoRig.from_calibration(calib)
    raise TypeError(f"expected StereoCalibration or StereoRig, got {type(calib).__name__}")


def triangulate(uv_left, uv_right, calib) -> np.ndarray:
    """3-D points (left camera frame, metres) from matched pixels, by the midpoint of the
    two back-projected rays (undistorted normalised coordinates).  NaN in, NaN out."""
    rig = as_rig(calib)
    uv_left = np.asarray(uv_left, np.float64).reshape(-1, 2)
    uv_right = np.asarray(uv_right, np.float64).reshape(-1, 2)
    if uv_left.shape != uv_right.shape:
        raise ValueError(f"uv_left {uv_left.shape} and uv_right {uv_right.shape} differ")
    out = np.full((len(uv_left), 3), np.nan)
    ok = np.isfinite(uv_left).all(1) & np.isfinite(uv_right).all(1)
    if not ok.any():
        return out
    nl = rig.left.normalised(uv_left[ok])
    nr = rig.right.normalised(uv_right[ok])
    dl = np.concatenate([nl, np.ones((ok.sum(), 1))], axis=1)
    dr_r = np.concatenate([nr, np.ones((ok.sum(), 1))], axis=1)
    Rt = rig.R.T
    dr = dr_r @ Rt.T  # right rays in the left frame
    c = -Rt @ rig.t  # right camera centre in the left frame
    # closest points o + s dl and c + r dr
    a = np.einsum("ij,ij->i", dl, dl)
    b = np.einsum("ij,ij->i", dl, dr)
    e = np.einsum("ij,ij->i", dr, dr)
    d1 = dl @ c
    d2 = dr @ c
    den = a * e - b * b
    s = (d1 * e - b * d2) / den
    r = (b * d1 - a * d2) / den
    out[ok] = 0.5 * (s[:, None] * dl + (c + r[:, None] * dr))
    return out


def project(xyz_left, calib, camera: str = "left") -> np.ndarray:
    """Pixels of left-frame points in the left or right image (`StereoRig.project`)."""
    return as_rig(calib).project(xyz_left, camera)


def essential(rig) -> np.ndarray:
    """E with ``x_r^T E x_l = 0`` for undistorted normalised points (``p_r = R p_l + t``)."""
    t = np.asarray(rig.t, float).reshape(3)
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ rig.R


def _normalised(uv, camera: Camera) -> np.ndarray:
    """`Camera.normalised` with NaN rows kept NaN."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    out = np.full((len(uv), 2), np.nan)
    ok = np.isfinite(uv).all(1)
    if ok.any():
        out[ok] = camera.normalised(uv[ok])
    return out


def epipolar_lines(uv_left, calib) -> np.ndarray:
    """(N, 3) epipolar lines of left pixels in the right camera's undistorted normalised
    plane, scaled so that ``|a x + b y + c|`` is the distance (a^2 + b^2 = 1)."""
    rig = as_rig(calib)
    nl = _normalised(uv_left, rig.left)
    xl = np.column_stack([nl, np.ones(len(nl))])
    lines = xl @ essential(rig).T
    nrm = np.hypot(lines[:, 0], lines[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return lines / nrm[:, None]


def epipolar_distance_px(uv_left, uv_right, calib) -> np.ndarray:
    """Distance (right-image pixels) of each right pixel from its left pixel's epipolar line."""
    rig = as_rig(calib)
    lines = epipolar_lines(uv_left, rig)
    nr = _normalised(uv_right, rig.right)
    f = 0.5 * (rig.K_right[0, 0] + rig.K_right[1, 1])
    return np.abs(lines[:, 0] * nr[:, 0] + lines[:, 1] * nr[:, 1] + lines[:, 2]) * f


@dataclass(frozen=True)
class FeatureGuess:
    """`feature_guess`'s result: ``params`` (N, 6) affine initial guesses (`AFFINE_PARAMS`,
    NaN where none), ``priority`` (N,) seed order (lower is more trustworthy: close to many
    consistent matches), and the matches kept (``uv_left``, ``uv_right``)."""

    params: np.ndarray
    priority: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    n_raw: int


def _to_u8(img) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype == np.uint8:
        return a
    return normalise_image(a).image.clip(0, 255).round().astype(np.uint8)


def feature_matches(left, right, *, mask=None, detector: str = "orb", n_features: int = 3000):
    """(uv_left, uv_right) of OpenCV feature matches: ORB (or SIFT) keypoints, a k-NN
    descriptor match with Lowe's ratio test (0.8)."""
    L8, R8 = _to_u8(left), _to_u8(right)
    if detector == "sift":
        det = cv2.SIFT_create(nfeatures=n_features)  # type: ignore[attr-defined]
        norm = cv2.NORM_L2
    elif detector == "orb":
        # small patches and a fine pyramid: speckle is a texture of a few pixels
        det = cv2.ORB_create(  # type: ignore[attr-defined]
            nfeatures=n_features, scaleFactor=1.3, nlevels=6, edgeThreshold=15, patchSize=15,
            fastThreshold=10,
        )
        norm = cv2.NORM_HAMMING
    else:
        raise ValueError(f"detector must be 'orb' or 'sift', got {detector!r}")
    m8 = None if mask is None else np.asarray(mask, bool).astype(np.uint8) * 255
    kl, dl = det.detectAndCompute(L8, m8)
    kr, dr = det.detectAndCompute(R8, None)
    if dl is None or dr is None or len(kl) < 4 or len(kr) < 4:
        raise ValueError("too few image features for an initial guess (no texture?)")
    matches = cv2.BFMatcher(norm).knnMatch(dl, dr, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 4:
        raise ValueError(f"only {len(good)} feature matches between the images: do they overlap?")
    a = np.array([kl[m.queryIdx].pt for m in good], np.float64)
    b = np.array([kr[m.trainIdx].pt for m in good], np.float64)
    return a, b


def _consistent(a, b, tol_px: float = 4.0, rounds: int = 2):
    """Matches whose displacement agrees with the median of their 8 nearest neighbours'
    (an outlier the epipolar test cannot see: a wrong point on the right line)."""
    from scipy.spatial import cKDTree

    for _ in range(rounds):
        if len(a) < 4:
            break
        d = b - a
        _, j = cKDTree(a).query(a, k=min(9, len(a)))
        med = np.median(d[j[:, 1:]], axis=1)
        keep = np.linalg.norm(d - med, axis=1) < tol_px
        a, b = a[keep], b[keep]
    return a, b


def fit_guess(a, b, pts, k: int = 8, cell_px: float = 20.0):
    """(params (N, 6) affine `AFFINE_PARAMS`, priority (N,)) from matches a -> b: the affine
    displacement field fitted to the ``k`` matches nearest each ``cell_px`` cell's centre
    (translation only where the fit is ill-posed), re-expanded about every point of the cell;
    priority = distance to the third nearest match + 10 x the fit's RMS residual (pixels;
    lower is more trustworthy)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    cell = np.floor(pts / cell_px).astype(np.int64)
    keys, inv = np.unique(cell, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    c = (keys + 0.5) * cell_px
    n = len(c)
    d = b - a
    kk = min(k, len(a))
    dist, j = cKDTree(a).query(c, k=kk)
    dist = dist.reshape(n, kk)
    j = j.reshape(n, kk)
    nbd = d[j]  # (n, kk, 2)
    A = np.concatenate([np.ones((n, kk, 1)), a[j] - c[:, None, :]], axis=2)
    sol = np.zeros((n, 3, 2))
    sol[:, 0] = np.median(nbd, axis=1)
    if kk >= 6:
        AtA = np.einsum("nki,nkj->nij", A, A) + 1e-9 * np.eye(3)
        fit = np.linalg.solve(AtA, np.einsum("nki,nkc->nic", A, nbd))
        sane = np.abs(fit[:, 1:]).max(axis=(1, 2)) < 0.5
        sol[sane] = fit[sane]
    resid = np.sqrt(np.mean((np.einsum("nki,nic->nkc", A, sol) - nbd) ** 2, axis=(1, 2)))
    s = sol[inv]  # (N, 3, 2): rows d0, d/dx, d/dy; columns u, v
    rel = pts - c[inv]
    d0 = s[:, 0] + rel[:, :1] * s[:, 1] + rel[:, 1:] * s[:, 2]
    params = np.column_stack([d0[:, 0], s[:, 1, 0], s[:, 2, 0], d0[:, 1], s[:, 1, 1], s[:, 2, 1]])
    near = np.linalg.norm(a[j[inv, 0]] - pts, axis=1)  # the point's own distance to a match
    return params, (dist[inv, min(2, kk - 1)] + 10.0 * resid[inv] + 1e-3 * near)


def feature_guess(left, right, uv_left, calib=None, *, mask=None, detector: str = "orb",
                  n_features: int = 3000, epipolar_tol_px: float = 2.0,
                  ) -> FeatureGuess:  # fmt: skip
    """Initial guesses for DIC on any rig, parallel or converging, from OpenCV feature
    matches (`feature_matches`); with a calibration only the matches within
    ``epipolar_tol_px`` of their epipolar line and in front of both cameras are kept; then
    those agreeing with their neighbours (`_consistent`); each point's guess is the local
    affine fit of `fit_guess`.  ``calib=None``: a 2-D (reference / deformed) pair.

    Raises:
      ValueError: when fewer than 4 consistent matches are found (no common texture, or a
        calibration that does not belong to these images).
    """
    a, b = feature_matches(left, right, mask=mask, detector=detector, n_features=n_features)
    n_raw = len(a)
    if calib is not None:
        rig = as_rig(calib)
        ok = epipolar_distance_px(a, b, rig) < epipolar_tol_px
        X = triangulate(a, b, rig)
        Xr = X @ rig.R.T + rig.t
        ok &= (X[:, 2] > 0) & (Xr[:, 2] > 0)
        a, b = a[ok], b[ok]
    a, b = _consistent(a, b)
    if len(a) < 4:
        raise ValueError(
            f"{n_raw} feature matches but fewer than 4 agree with "
            + ("the calibration's epipolar geometry: is the calibration for this camera pair "
               "(and left/right the right way round)?" if calib is not None else
               "their neighbours: do the images show the same speckle?")
        )  # fmt: skip
    params, priority = fit_guess(a, b, uv_left)
    return FeatureGuess(params, priority, a, b, n_raw)


def _sgbm_setup(rig, depth_range_m, scale):
    """Rectification and the SGBM disparity range for ``depth_range_m``: (R1, R2, P1, P2,
    (sw, sh), min_d, num_d, covered); ``covered`` is False where the range had to be clipped
    to the image (a converging rig) or is empty."""
    w, h = rig.size
    sw, sh = int(round(w * scale)), int(round(h * scale))
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        rig.K_left, rig.dist_left, rig.K_right, rig.dist_right, (w, h), rig.R,
        rig.t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0, newImageSize=(sw, sh),
    )  # fmt: skip
    f_rect = P1[0, 0]
    base = abs(P2[0, 3] / P2[0, 0])
    d_lo = f_rect * base / depth_range_m[1]
    d_hi = f_rect * base / depth_range_m[0]
    # never a disparity range wider than the rectified image: a converging rig's depth range
    # can ask for thousands of pixels (cv2 then fails to allocate 2^64 - n bytes); what SGBM
    # cannot cover is left NaN for the caller's other guesses
    want_min = int(np.floor(d_lo)) - 2
    min_d = max(want_min, -(sw // 2))
    max_num = ((sw - max(min_d, 0) - abs(min(min_d, 0)) - 2 * _SGBM_BLOCK) // 16) * 16
    if max_num < 16 or not np.isfinite(d_hi):
        return R1, R2, P1, P2, (sw, sh), min_d, 0, False
    want_num = int(np.ceil((d_hi - min_d) / 16.0) * 16)
    num_d = min(want_num, max_num)
    return R1, R2, P1, P2, (sw, sh), min_d, num_d, (num_d == want_num and min_d == want_min)


_SGBM_BLOCK = 5


def sgbm_covers(calib, depth_range_m=(0.15, 1.2), scale=0.5) -> bool:
    """Whether rectified SGBM can search this rig's whole disparity range (a near-parallel
    rig) -- a converging rig's range is wider than its rectified image."""
    return bool(_sgbm_setup(as_rig(calib), depth_range_m, scale)[-1])


def coarse_disparity_guess(left, right, uv_left, calib, *, depth_range_m=(0.15, 1.2), scale=0.5):
    """Integer-accuracy right-image positions of ``uv_left`` from SGBM on rectified,
    down-scaled images; NaN where SGBM has no disparity (or its range cannot reach)."""
    rig = as_rig(calib)
    R1, R2, P1, P2, (sw, sh), min_d, num_d, _ = _sgbm_setup(rig, depth_range_m, scale)
    out = np.full((len(np.asarray(uv_left).reshape(-1, 2)), 2), np.nan)
    if num_d < 16:
        return out
    bs = _SGBM_BLOCK
    sigma = 0.5 / scale
    ims = []
    for img, K, d, R, P in ((left, rig.K_left, rig.dist_left, R1, P1),
                            (right, rig.K_right, rig.dist_right, R2, P2)):  # fmt: skip
        mx, my = cv2.initUndistortRectifyMap(K, d, R, P, (sw, sh), cv2.CV_32FC1)
        blurred = cv2.GaussianBlur(img, (0, 0), sigma)
        ims.append(cv2.remap(blurred, mx, my, cv2.INTER_LINEAR).astype(np.uint8))
    sgbm = cv2.StereoSGBM_create(
        minDisparity=min_d, numDisparities=num_d, blockSize=bs, P1=8 * bs * bs,
        P2=32 * bs * bs, uniquenessRatio=5, disp12MaxDiff=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )  # fmt: skip
    disp = sgbm.compute(ims[0], ims[1]).astype(np.float32) / 16.0
    disp[disp < min_d] = np.nan
    rect = cv2.undistortPoints(
        np.asarray(uv_left, np.float64).reshape(-1, 1, 2), rig.K_left, rig.dist_left, R=R1, P=P1
    ).reshape(-1, 2)
    ix = np.clip(np.rint(rect[:, 0]).astype(int), 0, sw - 1)
    iy = np.clip(np.rint(rect[:, 1]).astype(int), 0, sh - 1)
    dd = disp[iy, ix]
    rr = np.column_stack([rect[:, 0] - dd, rect[:, 1]])
    # rectified right pixel -> normalised rectified ray -> right camera -> right pixel
    ray = np.column_stack([(rr[:, 0] - P2[0, 2]) / P2[0, 0], (rr[:, 1] - P2[1, 2]) / P2[1, 1],
                           np.ones(len(rr))])  # fmt: skip
    ray_r = ray @ R2  # R2^T applied to row vectors
    ok = np.isfinite(ray_r).all(1)
    if ok.any():
        out[ok] = rig.right.project(ray_r[ok])
    return out


def _fill_along_rows(pts, guess):
    """Fill SGBM holes by interpolating the guessed displacement along each grid row, so that
    IC-GN starts near the answer instead of searching blindly."""
    disp = guess - pts
    out = disp.copy()
    for y in np.unique(pts[:, 1]):
        row = np.flatnonzero(pts[:, 1] == y)
        ok = np.isfinite(disp[row, 0]) & np.isfinite(disp[row, 1])
        if ok.sum() == 0 or ok.all():
            continue
        x = pts[row, 0]
        xo = x[ok]
        for c in range(2):
            do = disp[row[ok], c]
            filled = np.interp(x, xo, do)
            # beyond the ends (SGBM leaves a band of numDisparities columns empty on the
            # left) extrapolate the trend of the nearest valid points linearly
            for end, sel in ((xo[0], x < xo[0]), (xo[-1], x > xo[-1])):
                if sel.any() and ok.sum() >= 4:
                    near = np.argsort(np.abs(xo - end))[: min(12, ok.sum())]
                    a, b = np.polyfit(xo[near], do[near], 1)
                    filled[sel] = a * x[sel] + b
            out[row[~ok], c] = filled[~ok]
    return pts + out


GUESSES = ("features", "sgbm", "auto")


def reconstruct_pair(
    left,
    right,
    calib,
    *,
    step: int = 5,
    subset: int = 21,
    shape: str = "quadratic",
    roi=None,
    mask=None,
    depth_range_m=(0.15, 1.2),
    zncc_min: float = 0.9,
    guess: str = "auto",
    epipolar_tol_px: float | None = 1.0,
    num_threads: int | None = None,
    **correlate_kw,
) -> PointCloud:
    """Reconstruct one stereo pair: a ``step``-pitch grid on the left image matched in the
    right one and triangulated.

    Args:
      left, right: (H, W) single-channel images of any depth (8/12/16-bit, float; NaN and
        saturated pixels are masked with their own reason).
      calib: `StereoCalibration` (or `StereoRig`).
      shape: subset shape function; "quadratic" by default because an affine subset on a
        curved sheet is biased along the normal (about 0.1 mm on an 80 mm radius at 300 mm).
      roi: optional (x0, y0, x1, y1) pixel box of the grid on the left image.
      mask: optional bool (H, W) left-image mask, True where the surface is usable (holes,
        background False); masked subsets are invalid.
      depth_range_m: (near, far) bounds of the SGBM disparity search ("sgbm" guesses).
      guess: where the seeds' initial guesses come from: "features" (ORB matches filtered by
        the epipolar geometry, any rig), "sgbm" (rectified SGBM: near-parallel rigs whose
        disparity range fits the image), "auto" (SGBM where it covers the rig's whole range,
        as it costs a third of the features' time; features otherwise or where SGBM finds
        nothing; and SGBM where features fail).
      epipolar_tol_px: a match farther than this from its epipolar line (right-image pixels)
        is invalid (Reason.EPIPOLAR); None: no check.
      correlate_kw: passed to `correlate` (e.g. ``prefilter_sigma``, ``max_iter``).

    Raises:
      ValueError: mismatched sizes, a calibration for another resolution, unusable images,
        an empty ROI, or no initial guess at all.
    """
    import time

    rig = as_rig(calib)
    if guess not in GUESSES:
        raise ValueError(f"guess must be one of {GUESSES}, got {guess!r}")
    t0 = time.perf_counter()
    nl = normalise_image(left, "left")
    nr = normalise_image(right, "right")
    L, R = nl.image, nr.image
    if L.shape != R.shape:
        raise ValueError(f"left {L.shape} and right {R.shape} images differ in size")
    if (L.shape[1], L.shape[0]) != tuple(rig.size):
        raise ValueError(
            f"images are {L.shape[1]}x{L.shape[0]} but the calibration is for "
            f"{rig.size[0]}x{rig.size[1]}"
        )
    pts = grid_points(L.shape, step=step, subset=subset, roi=roi)
    if len(pts) == 0:
        raise ValueError("the ROI holds no grid point whose subset fits in the image")
    u8 = [np.clip(np.rint(im), 0, 255).astype(np.uint8) for im in (L, R)]
    stats: dict = {"guess": None}
    initial = None
    priority = None
    why = None
    use_sgbm_first = guess == "sgbm" or (guess == "auto" and sgbm_covers(rig, depth_range_m))
    if use_sgbm_first:
        g = coarse_disparity_guess(u8[0], u8[1], pts, rig, depth_range_m=depth_range_m)
        if np.isfinite(g).all(1).mean() >= 0.05 or guess == "sgbm":
            if np.isfinite(g).any():
                initial = _fill_along_rows(pts, g) - pts
                stats.update(guess="sgbm")
        why = "SGBM found (almost) no disparity"
    if initial is None and guess in ("features", "auto"):
        try:
            fg = feature_guess(u8[0], u8[1], pts, rig, mask=mask)
            initial, priority = fg.params, fg.priority
            stats.update(guess="features", feature_matches=len(fg.uv_left),
                         feature_matches_raw=fg.n_raw)  # fmt: skip
        except ValueError as exc:
            why = str(exc) if not use_sgbm_first else f"{why}; {exc}"
            if guess == "features":
                raise
    if initial is None and not use_sgbm_first:
        g = coarse_disparity_guess(u8[0], u8[1], pts, rig, depth_range_m=depth_range_m)
        if not np.isfinite(g).any():
            raise ValueError(
                "no initial guess: " + (f"{why}; " if why else "")
                + "SGBM found no disparity (its range cannot cover this rig)"
            )
        initial = _fill_along_rows(pts, g) - pts
        stats.update(guess="sgbm", features_failed=why)
    if initial is None:
        raise ValueError(f"no initial guess: {why}")
    t_guess = time.perf_counter() - t0
    epi = None
    if epipolar_tol_px is not None:
        epi = Epipolar(epipolar_lines(pts, rig), rig.K_right, rig.dist_right,
                       float(epipolar_tol_px))  # fmt: skip
    sigma = correlate_kw.pop("prefilter_sigma", 0.6)
    # the images are normalised once here; their bad / saturated masks travel with them
    sl = replace(spline_image(L, prefilter_sigma=sigma, normalise=False), bad=nl.bad,
                 saturated=nl.saturated)  # fmt: skip
    sr = replace(spline_image(R, prefilter_sigma=sigma, normalise=False), bad=nr.bad,
                 saturated=nr.saturated)  # fmt: skip
    res = correlate(
        sl, sr, pts, subset=subset, shape=shape, initial=initial, mask=mask, zncc_min=zncc_min,
        epipolar=epi, seed_priority=priority, num_threads=num_threads, **correlate_kw,
    )  # fmt: skip
    xyz = triangulate(pts, res.points, rig)
    xyz[~res.valid] = np.nan
    valid = res.valid & np.isfinite(xyz).all(1) & (xyz[:, 2] > 0)
    x0, y0 = pts[:, 0].min(), pts[:, 1].min()
    grid_ij = np.column_stack([np.rint((pts[:, 1] - y0) / step), np.rint((pts[:, 0] - x0) / step)])
    stats.update(time_guess_s=t_guess, time_total_s=time.perf_counter() - t0,
                 reasons=res.reason_counts(),
                 seeds=int(np.sum(res.valid & (np.asarray(res.grown_from) < 0))))  # fmt: skip
    return PointCloud(
        xyz, grid_ij.astype(np.int64), pts, res.points, res.zncc, valid, step, res.reason, stats
    )
