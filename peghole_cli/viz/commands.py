"""An ordered buffer of meshcat commands: one scene description, two outlets.

The scene builders write into a `CommandBuffer`; the buffer then either becomes a self-contained
HTML page (`static_html`: the viewer's three.js bundle plus the commands, decoded synchronously in
order, so the page needs no server and opens from a file) or is sent to a running meshcat server
(`send_to`).  Commands are packed exactly as meshcat-python's `ViewerWindow.send` packs them.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import umsgpack
from meshcat.commands import Delete, SetAnimation, SetObject, SetProperty, SetTransform
from meshcat.path import Path as MeshcatPath

ROOT = "/meshcat"
"""meshcat-python's root path; the viewer's scene-tree GUI lists what lies under it."""


def _path(path: str) -> MeshcatPath:
    return MeshcatPath(tuple(p for p in path.split("/") if p))


def viewer_js_path() -> Path:
    import meshcat

    return Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js"


@dataclass(frozen=True)
class Packed:
    """One command as it crosses the wire: (type, path, msgpack body)."""

    type: str
    path: str
    data: bytes


def pack(command) -> Packed:
    lowered = command.lower()
    return Packed(lowered["type"], lowered["path"], umsgpack.packb(lowered))


_F64 = np.dtype([("tag", "u1"), ("value", ">f8")])


def pack_set_transform(path: bytes, T: np.ndarray) -> bytes:
    """meshcat's SetTransform message, byte for byte what ``umsgpack.packb`` makes of
    ``{"type": "set_transform", "path": path, "matrix": <16 floats, column-major>}``, packed
    with numpy (pure-Python msgpack costs ~30 µs per matrix; this ~3 µs)."""
    floats = np.empty(16, dtype=_F64)
    floats["tag"] = 0xCB
    floats["value"] = np.asarray(T, dtype=float).T.ravel()
    return b"".join((_HEAD, _str(b"path"), _str(path), _str(b"matrix"), b"\xdc\x00\x10",
                     floats.tobytes()))


def _str(s: bytes) -> bytes:
    n = len(s)
    return (bytes([0xA0 | n]) if n < 32 else b"\xd9" + bytes([n]) if n < 256
            else b"\xda" + n.to_bytes(2, "big")) + s


_HEAD = b"\x83" + _str(b"type") + _str(b"set_transform")


class CommandBuffer:
    """Records meshcat commands in order; the same calls as meshcat's Visualizer, by path."""

    def __init__(self) -> None:
        self.commands: list[Packed] = []

    def set_object(self, path: str, geometry_or_object, material=None) -> None:
        self.commands.append(pack(SetObject(geometry_or_object, material, _path(path))))

    def set_transform(self, path: str, T_parent_node: np.ndarray) -> None:
        self.commands.append(pack(SetTransform(np.asarray(T_parent_node, dtype=float),
                                               _path(path))))

    def set_property(self, path: str, key: str, value) -> None:
        self.commands.append(pack(SetProperty(key, value, _path(path))))

    def set_animation(self, animation, play: bool = False, repetitions: int = 1) -> None:
        self.commands.append(pack(SetAnimation(animation, play=play, repetitions=repetitions)))

    def delete(self, path: str) -> None:
        self.commands.append(pack(Delete(_path(path))))

    def __len__(self) -> int:
        return len(self.commands)

    def nbytes(self) -> int:
        return sum(len(c.data) for c in self.commands)

    # ------------------------------------------------------------------ outlets

    def static_html(self, title: str = "peghole viz", extra_js: str = "") -> str:
        """A page that holds the viewer bundle and every command; opens from a file, no server."""
        js = viewer_js_path().read_text(encoding="utf-8")
        if "</script" in js:  # would end the inline script early
            raise RuntimeError(f"{viewer_js_path()}: cannot be inlined (contains '</script')")
        cmds = ",\n".join('"' + base64.b64encode(c.data).decode("ascii") + '"'
                          for c in self.commands)
        return _PAGE.format(title=html.escape(title), js=js, commands=cmds, extra_js=extra_js)

    def write_static_html(self, path: Path, title: str = "peghole viz", extra_js: str = "") -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.static_html(title, extra_js), encoding="utf-8")
        tmp.replace(path)
        return path

    def send_to(self, zmq_url: str, timeout_ms: int = 10_000) -> None:
        """Send every command to a meshcat server (REQ/REP, one reply per command)."""
        import zmq

        sock: zmq.Socket = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
        sock.connect(zmq_url)
        try:
            for c in self.commands:
                sock.send_multipart([c.type.encode(), c.path.encode(), c.data])
                reply = sock.recv()
                if reply != b"ok":
                    raise RuntimeError(f"meshcat server refused {c.type} {c.path}: {reply!r}")
        except zmq.error.Again:
            raise RuntimeError(f"meshcat server at {zmq_url} did not answer") from None
        finally:
            sock.close()


_PAGE = """<!DOCTYPE html>
<html>
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ margin: 0; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<script>
{js}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
(function () {{
  var commands = [
{commands}
  ];
  for (var i = 0; i < commands.length; i++) {{
    var s = atob(commands[i]);
    var bytes = new Uint8Array(s.length);
    for (var j = 0; j < s.length; j++) bytes[j] = s.charCodeAt(j);
    viewer.handle_command_bytearray(bytes);
  }}
}})();
{extra_js}
</script>
</body>
</html>
"""
