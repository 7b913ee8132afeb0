"""A small PLY reader: ASCII and binary (little or big endian) vertex/face elements.

Enough for the clouds and meshes peghole writes (``vertex`` with x y z and optional scalar
properties such as ``zncc`` or colours, ``face`` with a ``vertex_indices`` list); other elements
are read past and dropped.  Polygons with more than three corners are split into triangle fans.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from peghole_cli.errors import InputError

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str, str | None]] = field(default_factory=list)
    """(name, dtype, list count dtype or None)."""


@dataclass(frozen=True)
class PlyData:
    """Attributes: points (N, 3) float64; faces (M, 3) int64 or None; scalars: other vertex
    properties."""

    points: np.ndarray
    faces: np.ndarray | None
    scalars: dict[str, np.ndarray]


def _header(raw: bytes, path: Path) -> tuple[str, list[_Element], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file")
    nl = raw.find(b"\n", end)
    body = nl + 1 if nl >= 0 else len(raw)
    fmt, elements = None, []
    for line in raw[:end].decode("ascii", "replace").splitlines()[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format":
            fmt = w[1]
        elif w[0] == "element":
            elements.append(_Element(w[1], int(w[2])))
        elif w[0] == "property" and elements:
            if w[1] == "list":
                elements[-1].props.append((w[4], _TYPES[w[3]], _TYPES[w[2]]))
            else:
                elements[-1].props.append((w[2], _TYPES[w[1]], None))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, body


def _fan(polys: list[np.ndarray]) -> np.ndarray:
    tris = [np.column_stack([np.full(len(p) - 2, p[0]), p[1:-1], p[2:]])
            for p in polys if len(p) >= 3]
    return np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)


def _read_binary(buf: memoryview, pos: int, el: _Element, endian: str):
    """Returns (structured array or list of per-row tuples, new position)."""
    if all(cnt is None for _, _, cnt in el.props):
        dt = np.dtype([(n, endian + t) for n, t, _ in el.props])
        arr = np.frombuffer(buf, dtype=dt, count=el.count, offset=pos)
        return arr, pos + el.count * dt.itemsize
    # Rows with lists: a fixed-size fast path for the common all-triangles face element.
    if len(el.props) == 1 and el.count:
        n, t, cnt = el.props[0]
        if cnt is None:
            raise ValueError(f"element {el.name}: expected a list property")
        ct = np.dtype(endian + cnt)
        k = int(np.frombuffer(buf, dtype=ct, count=1, offset=pos)[0])
        dt = np.dtype([("n", ct), ("idx", endian + t, (k,))])
        if pos + el.count * dt.itemsize <= len(buf):
            arr = np.frombuffer(buf, dtype=dt, count=el.count, offset=pos)
            if np.all(arr["n"] == k):
                return {n: arr["idx"]}, pos + el.count * dt.itemsize
    rows: dict[str, list] = {n: [] for n, _, _ in el.props}
    for _ in range(el.count):
        for n, t, cnt in el.props:
            if cnt is None:
                v = np.frombuffer(buf, dtype=endian + t, count=1, offset=pos)
                pos += v.itemsize
                rows[n].append(v[0])
            else:
                ct = np.dtype(endian + cnt)
                k = int(np.frombuffer(buf, dtype=ct, count=1, offset=pos)[0])
                pos += ct.itemsize
                v = np.frombuffer(buf, dtype=endian + t, count=k, offset=pos)
                pos += v.nbytes
                rows[n].append(v)
    return rows, pos


def read_ply(path: str | Path) -> PlyData:
    """Read a PLY file; raises `InputError` for anything that is not a readable PLY."""
    path = Path(path)
    raw = path.read_bytes()
    fmt, elements, pos = _header(raw, path)
    data: dict[str, Any] = {}
    try:
        if fmt == "ascii":
            lines = raw[pos:].decode("ascii").split("\n")
            li = 0
            for el in elements:
                chunk = lines[li: li + el.count]
                li += el.count
                if all(cnt is None for _, _, cnt in el.props):
                    arr = np.loadtxt(chunk, ndmin=2) if el.count else np.zeros((0, len(el.props)))
                    data[el.name] = {n: arr[:, i] for i, (n, _, _) in enumerate(el.props)}
                else:
                    polys = [np.array(ln.split()[1:], dtype=np.int64) for ln in chunk]
                    data[el.name] = {el.props[0][0]: polys}
        else:
            endian = "<" if fmt == "binary_little_endian" else ">"
            buf = memoryview(raw)
            for el in elements:
                data[el.name], pos = _read_binary(buf, pos, el, endian)
    except (ValueError, IndexError, KeyError) as exc:
        raise InputError(f"{path}: truncated or malformed PLY ({exc})") from None
    vert = data.get("vertex")
    if vert is None:
        raise InputError(f"{path}: PLY has no vertex element")
    names = vert.dtype.names if isinstance(vert, np.ndarray) else tuple(vert)
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path}: PLY vertices have no x y z")
    points = np.column_stack([np.asarray(vert[c], dtype=np.float64) for c in "xyz"])
    scalars = {n: np.asarray(vert[n], dtype=np.float64) for n in names if n not in ("x", "y", "z")}
    faces = None
    face = data.get("face")
    if face is not None:
        key = next(iter(face))
        idx = face[key]
        faces = (idx.astype(np.int64) if isinstance(idx, np.ndarray) and idx.ndim == 2
                 and idx.shape[1] == 3 else _fan([np.asarray(p) for p in idx]))
        if len(faces) and (faces.min() < 0 or faces.max() >= len(points)):
            raise InputError(f"{path}: PLY face indices out of range")
    return PlyData(points, faces, scalars)
