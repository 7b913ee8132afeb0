"""Minimal PLY reader/writer (ASCII and binary little-endian) for point clouds and meshes.

Vertex properties are any 1-D numeric columns (float32/float64/int32/uint8...); faces are
triangles written as the usual ``list uchar int vertex_indices``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
    "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2",
    "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8",
}  # fmt: skip
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
              "u4": "uint", "f4": "float", "f8": "double"}  # fmt: skip


def write_ply(
    path, vertex: dict[str, np.ndarray], faces: np.ndarray | None = None, *, binary=True
) -> Path:
    """Write vertex columns (all of length N) and optional (F, 3) triangles to ``path``."""
    path = Path(path)
    if not vertex:
        raise ValueError("write_ply needs at least one vertex property (e.g. x, y, z)")
    cols = {}
    n = None
    for name, col in vertex.items():
        a = np.asarray(col)
        if a.ndim != 1:
            raise ValueError(f"vertex property {name!r} must be 1-D, got shape {a.shape}")
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        if a.dtype.kind == "i" and a.dtype.itemsize == 8:
            a = a.astype(np.int32)
        if a.dtype.kind == "u" and a.dtype.itemsize == 8:
            a = a.astype(np.uint32)
        if a.dtype.str[1:] not in _NP_TO_PLY:
            raise ValueError(f"vertex property {name!r} has unsupported dtype {a.dtype}")
        if n is None:
            n = len(a)
        elif len(a) != n:
            raise ValueError(f"vertex property {name!r} has {len(a)} rows, expected {n}")
        cols[name] = a
    fmt = "binary_little_endian" if binary else "ascii"
    lines = ["ply", f"format {fmt} 1.0", "comment written by peghole_cli.dic",
             f"element vertex {n}"]
    for name, a in cols.items():
        lines.append(f"property {_NP_TO_PLY[a.dtype.str[1:]]} {name}")
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(header)
        if binary:
            dt = np.dtype([(k, "<" + a.dtype.str[1:]) for k, a in cols.items()])
            assert n is not None  # at least one column (checked above)
            rec = np.empty(n, dt)
            for k, a in cols.items():
                rec[k] = a
            fh.write(rec.tobytes())
            if faces is not None:
                fdt = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
                frec = np.empty(len(faces), fdt)
                frec["n"] = 3
                frec["v"] = faces
                fh.write(frec.tobytes())
        else:
            table = np.column_stack([a.astype(np.float64) for a in cols.values()])
            fmts = ["%d" if a.dtype.kind in "iu" else "%.9g" for a in cols.values()]
            np.savetxt(fh, table, fmt=fmts)
            if faces is not None:
                np.savetxt(fh, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")
    return path


def read_ply(path) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """Read what `write_ply` writes: (vertex columns, (F, 3) faces or None)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path} is not a PLY file")
    body_start = data.index(b"\n", end) + 1
    header = data[:body_start].decode("ascii").splitlines()
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            elements[-1][2].append(tok[1:])
    if fmt not in ("ascii", "binary_little_endian"):
        raise ValueError(f"unsupported PLY format {fmt!r}")
    vertex: dict[str, np.ndarray] = {}
    faces = None
    if fmt == "ascii":
        rows = data[body_start:].decode("ascii").split("\n")
        pos = 0
        for name, count, props in elements:
            chunk = [r.split() for r in rows[pos : pos + count]]
            pos += count
            if name == "vertex":
                arr = np.array(chunk, dtype=np.float64).reshape(count, len(props))
                for k, (typ, pname) in enumerate(props):
                    vertex[pname] = arr[:, k].astype(_PLY_TYPES[typ])
            elif name == "face":
                faces = np.array([[int(v) for v in r[1:4]] for r in chunk], np.int32)
        return vertex, faces
    off = body_start
    for name, count, props in elements:
        if name == "face":
            if props[0][0] != "list":
                raise ValueError("face element must be a vertex_indices list")
            cnt_t, idx_t = _PLY_TYPES[props[0][1]], _PLY_TYPES[props[0][2]]
            fdt = np.dtype([("n", "<" + cnt_t), ("v", "<" + idx_t, (3,))])
            frec = np.frombuffer(data, fdt, count, off)
            if count and np.any(frec["n"] != 3):
                raise ValueError("only triangle faces are supported")
            faces = frec["v"].astype(np.int32)
            off += fdt.itemsize * count
        else:
            dt = np.dtype([(p[1], "<" + _PLY_TYPES[p[0]]) for p in props])
            rec = np.frombuffer(data, dt, count, off)
            off += dt.itemsize * count
            if name == "vertex":
                vertex = {p[1]: rec[p[1]].copy() for p in props}
    return vertex, faces
