"""The local web server of ``vfa view``: serves one output folder on 127.0.0.1 (stdlib
``http.server``), with HTTP range requests (a browser seeks ``preview.mp4`` with them), only the
files inside that folder, and, in memory, ``error.json`` + ``error.bin`` (the heat map against a
ground truth) and a ``viewer.html`` when the folder has none (an output of an older vfa)."""

from __future__ import annotations

import json
import mimetypes
import posixpath
import struct
import threading
import zipfile
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np

from vfa.errors import InputError

__all__ = ["ViewerServer", "load_truth", "read_npz_frames", "glb_extras"]

_TYPES = {".glb": "model/gltf-binary", ".mp4": "video/mp4", ".html": "text/html; charset=utf-8",
          ".json": "application/json", ".bin": "application/octet-stream", ".png": "image/png",
          ".npz": "application/octet-stream", ".pc2": "application/octet-stream"}


def glb_extras(path) -> dict:
    """The top-level ``extras`` of a ``.glb`` (``{}`` when it has none)."""
    with open(path, "rb") as f:
        head = f.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            raise ValueError("not a binary glTF file")
        (jlen,) = struct.unpack_from("<I", head, 12)
        doc = json.loads(f.read(jlen))
    return doc.get("extras") or {}


def read_npz_frames(path, name: str = "positions", stop: int | None = None) -> np.ndarray:
    """The first ``stop`` frames of array ``name`` of an ``.npz`` without reading the rest
    (``animation.npz`` may hold thousands of frames)."""
    with zipfile.ZipFile(path) as zf:
        with zf.open(f"{name}.npy") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(fh)
            if fortran or dtype.hasobject:
                raise ValueError(f"{path}: {name} is not a plain C-order array")
            n = shape[0] if stop is None else min(stop, shape[0])
            count = n * int(np.prod(shape[1:], dtype=np.int64))
            data = np.frombuffer(fh.read(count * dtype.itemsize), dtype=dtype, count=count)
    return data.reshape((n,) + tuple(shape[1:]))


def load_truth(path) -> np.ndarray:
    """Ground-truth positions ``(T, V, 3)`` from an ``.npz`` (``positions`` or ``vertices``) or ``.npy``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError("no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:
        raise ValueError(f"not a NumPy .npz/.npy file ({str(err).splitlines()[0][:120]})") from None
    if isinstance(data, np.lib.npyio.NpzFile):
        with data:
            key = next((k for k in ("positions", "vertices") if k in data.files), None)
            if key is None:
                raise ValueError(f"holds no 'positions' or 'vertices' array (has {', '.join(data.files) or 'none'})")
            data = data[key]
    data = np.asarray(data)
    if data.ndim != 3 or data.shape[2] != 3 or not np.issubdtype(data.dtype, np.floating):
        raise ValueError(f"ground truth should be float (T, V, 3) positions, got {data.dtype} {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError("ground truth has NaN or infinite positions")
    return data


class ViewerServer:
    """Serve ``root`` on ``127.0.0.1:port`` (0: a free port); ``url`` is the viewer page."""

    def __init__(self, root, port: int = 0):
        root = Path(root)
        if not root.is_dir():
            raise InputError("not a folder (give the --out folder of `vfa animate`)", root)
        if not (root / "animation.glb").is_file():
            raise InputError("has no animation.glb: not an output folder of `vfa animate`", root)
        self.root = root.resolve()
        self.virtual: dict[str, tuple[bytes, str]] = {}
        self.generated = not (root / "viewer.html").is_file()
        if self.generated:
            self.virtual["/viewer.html"] = (self._make_viewer().encode("utf-8"), _TYPES[".html"])
        handler = _handler(self)
        try:
            self.httpd = ThreadingHTTPServer(("127.0.0.1", int(port)), handler)
        except OSError as err:
            raise InputError(f"cannot serve on 127.0.0.1:{port} ({err.strerror or err})") from None
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self._lock = threading.Lock()
        self._thread = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/viewer.html"

    def _make_viewer(self) -> str:
        from vfa.export.viewer import viewer_html, viewer_camera
        from vfa.geometry.camera import estimate_front, frame_mesh
        from vfa.geometry.mesh import load_mesh

        glb = self.root / "animation.glb"
        try:
            extras = glb_extras(glb)
            mesh = load_mesh(glb)
        except InputError:
            raise
        except Exception as err:
            raise InputError(f"cannot read it ({str(err).splitlines()[0][:160]})", glb) from None
        fps = extras.get("fps")
        frames = extras.get("frames")
        if fps is None or frames is None:
            npz = self.root / "animation.npz"
            if not npz.is_file():
                raise InputError("the glb carries no fps and there is no animation.npz beside it", glb)
            with np.load(npz, allow_pickle=False) as z:
                fps = float(z["fps"])
            frames = _count_targets(glb)
        front = estimate_front(mesh.vertices, mesh.faces)
        cam = frame_mesh(mesh.vertices, 256, 256, front=front, up=np.array([0.0, 1.0, 0.0]), faces=mesh.faces)
        center = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
        config = {"glb": "animation.glb",
                  "preview": "preview.mp4" if (self.root / "preview.mp4").is_file() else None,
                  "fps": float(fps), "frames": int(frames), "frames_total": int(extras.get("frames_total", frames)),
                  "camera": viewer_camera(cam, center), "out_dir": str(self.root)}
        return viewer_html(config)

    def set_truth(self, truth: np.ndarray) -> dict:
        """Serve the heat map of ``animation.npz`` against ``truth (T, V, 3)`` (first glb frames)."""
        from vfa.export.viewer import error_maps

        npz = self.root / "animation.npz"
        if not npz.is_file():
            raise ValueError(f"the heat map needs {npz}")
        extras = glb_extras(self.root / "animation.glb")
        n = int(extras.get("frames", len(truth)))
        pos = read_npz_frames(npz, "positions", stop=min(n, len(truth)))
        if truth.shape[1] != pos.shape[1]:
            raise ValueError(f"ground truth has {truth.shape[1]} vertices, the animation {pos.shape[1]}")
        err, header = error_maps(pos, truth[: len(pos)])
        self.virtual["/error.json"] = (json.dumps(header).encode(), _TYPES[".json"])
        self.virtual["/error.bin"] = (np.ascontiguousarray(err, dtype="<f4").tobytes(), _TYPES[".bin"])
        return header

    def start(self) -> threading.Thread:
        """Serve in a daemon thread (until :meth:`close`)."""
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        daemon=True)
        self._thread.start()
        return self._thread

    def close(self) -> None:
        with self._lock:
            if self.httpd is not None:
                if self._thread is not None:  # shutdown() waits for a serve_forever that must have begun
                    self.httpd.shutdown()
                    self._thread.join(timeout=5)
                self.httpd.server_close()
                self.httpd = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def resolve(self, url_path: str) -> Path | None:
        """The file under ``root`` that ``url_path`` names, or None (outside it, hidden, missing)."""
        p = posixpath.normpath(unquote(url_path))
        parts = [s for s in p.split("/") if s]
        if not parts or any(s in ("..", ".") or s.startswith(".") for s in parts):
            return None
        f = self.root.joinpath(*parts)
        try:
            f.resolve().relative_to(self.root)
        except ValueError:
            return None
        return f if f.is_file() else None


def _count_targets(glb) -> int:
    with open(glb, "rb") as f:
        f.seek(12)
        (jlen,) = struct.unpack("<I", f.read(4))
        f.seek(20)
        doc = json.loads(f.read(jlen))
    return len(doc["meshes"][0]["primitives"][0].get("targets", []))


def _handler(server: ViewerServer):
    class Handler(BaseHTTPRequestHandler):
        server_version = "vfa-view"

        def log_message(self, format, *args):  # quiet
            pass

        def do_HEAD(self):
            self._serve(head=True)

        def do_GET(self):
            self._serve(head=False)

        def _serve(self, head: bool):
            path = urlsplit(self.path).path
            if path in ("", "/"):
                self.send_response(HTTPStatus.FOUND)
                self.send_header("Location", "/viewer.html")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            if path in server.virtual:
                body, ctype = server.virtual[path]
                return self._send_bytes(body, ctype, head)
            f = server.resolve(path)
            if f is None:
                self.send_error(HTTPStatus.NOT_FOUND)
                return
            ctype = _TYPES.get(f.suffix.lower()) or mimetypes.guess_type(f.name)[0] or "application/octet-stream"
            size = f.stat().st_size
            start, stop = self._range(size)
            if start is None:
                return
            with open(f, "rb") as fh:
                self._headers(ctype, size, start, stop)
                if head:
                    return
                fh.seek(start)
                left = stop - start
                while left > 0:
                    chunk = fh.read(min(left, 1 << 20))
                    if not chunk:
                        break
                    try:
                        self.wfile.write(chunk)
                    except (BrokenPipeError, ConnectionResetError):
                        return
                    left -= len(chunk)

        def _send_bytes(self, body: bytes, ctype: str, head: bool):
            start, stop = self._range(len(body))
            if start is None:
                return
            self._headers(ctype, len(body), start, stop)
            if not head:
                try:
                    self.wfile.write(body[start:stop])
                except (BrokenPipeError, ConnectionResetError):
                    pass

        def _range(self, size: int):
            """(start, stop) of the requested bytes; (None, None) after answering 416."""
            self._partial = False
            spec = self.headers.get("Range")
            if not spec or not spec.startswith("bytes=") or "," in spec:
                return 0, size
            a, _, b = spec[6:].strip().partition("-")
            try:
                if a == "":  # the last b bytes
                    start, stop = max(0, size - int(b)), size
                else:
                    start, stop = int(a), (int(b) + 1 if b else size)
            except ValueError:
                return 0, size
            stop = min(stop, size)
            if start >= size or start >= stop:
                self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
                self.send_header("Content-Range", f"bytes */{size}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return None, None
            self._partial = True
            return start, stop

        def _headers(self, ctype: str, size: int, start: int, stop: int):
            self.send_response(HTTPStatus.PARTIAL_CONTENT if self._partial else HTTPStatus.OK)
            self.send_header("Content-Type", ctype)
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("Cache-Control", "no-cache")
            if self._partial:
                self.send_header("Content-Range", f"bytes {start}-{stop - 1}/{size}")
            self.send_header("Content-Length", str(stop - start))
            self.end_headers()

    return Handler
