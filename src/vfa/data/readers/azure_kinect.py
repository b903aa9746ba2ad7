"""Azure Kinect ``.mkv`` recordings, read without the Azure Kinect SDK.

What a k4arecorder file holds (checked on the real recording in ``shared/data/azure-kinect``):

- tracks tagged ``K4A_COLOR_TRACK`` (MJPG/BGRA/NV12/YUY2; mode tag ``K4A_COLOR_MODE`` such as
  ``MJPG_720P``) and ``K4A_DEPTH_TRACK`` (FourCC ``b16g``: 16-bit **big-endian** millimetres,
  0 = invalid; mode tag ``K4A_DEPTH_MODE`` such as ``NFOV_UNBINNED``), plus IR and IMU;
- a ``calibration.json`` attachment: per camera, 14 Brown-Conrady parameters ``cx, cy, fx, fy,
  k1..k6, codx, cody, p2, p1`` normalised by the sensor size with (0,0) at the corner of the
  first pixel, ``MetricRadius``, and ``Rt`` = the transform from the depth camera (the
  reference, identity ``Rt``) into that camera, translation in metres;
- a capture's color and depth blocks share a timestamp (offset by ``K4A_DEPTH_DELAY_NS``).

The stream yields the color image **undistorted** into a pinhole camera with the color
camera's mode-specific ``fx, fy, cx, cy`` (``K``), and depth **registered** into that camera:
each depth pixel is unprojected through the depth camera's distortion model (vectorised
Newton inversion, rays cached once per stream), moved by the depth->color extrinsics, projected
with ``K`` and splatted with a z-buffer (``np.minimum.at``) over an ``s x s`` footprint,
``s`` per depth pixel the ceiling of the spacing of its neighbouring rays in color pixels
(the wide-angle depth lens spreads them towards its edges), so the lower-resolution depth
leaves (almost) no holes: on the real calibration, a flat wall leaves 9-23 isolated empty
pixels of ~670k covered, all at the periphery.
``undistort=False`` keeps the raw color image and projects depth through the color
distortion instead (``K`` then ignores the lens distortion).
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vfa.data.readers.base import RGBDStream, warn_stopped
from vfa.errors import InputError

# Mode tables of the Azure Kinect SDK (mode_specific_calibration.c):
# (calibration image binned resolution, crop offset, output resolution), all (x, y).
DEPTH_MODES = {
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "PASSIVE_IR": ((1024, 1024), (0, 0), (1024, 1024)),
}
COLOR_RESOLUTIONS = {
    "720P": ((1280, 960), (0, 120), (1280, 720)),
    "1080P": ((1920, 1440), (0, 180), (1920, 1080)),
    "1440P": ((2560, 1920), (0, 240), (2560, 1440)),
    "1536P": ((2048, 1536), (0, 0), (2048, 1536)),
    "2160P": ((3840, 2880), (0, 360), (3840, 2160)),
    "3072P": ((4096, 3072), (0, 0), (4096, 3072)),
}
_MODELS = {"CALIBRATION_LensDistortionModelBrownConrady": 2.0,
           "CALIBRATION_LensDistortionModelRational6KT": 1.0}  # tangential cross-term factor


@dataclass(frozen=True)
class CameraModel:
    """A camera of one mode: pixel intrinsics (OpenCV convention, pixel centres at integers)
    and the Azure Kinect Brown-Conrady distortion (rational radial ``k1..k6``, tangential
    ``p1, p2``, centre of distortion ``codx, cody``), valid up to ``metric_radius``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple = (0.0,) * 6
    p1: float = 0.0
    p2: float = 0.0
    codx: float = 0.0
    cody: float = 0.0
    metric_radius: float = 1.7
    tangential: float = 2.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def distort(self, x, y):
        """Ideal normalised coordinates ``(...)`` -> distorted normalised, and validity."""
        k1, k2, k3, k4, k5, k6 = self.k
        xp, yp = x - self.codx, y - self.cody
        rs = xp * xp + yp * yp
        a = 1 + rs * (k1 + rs * (k2 + rs * k3))
        b = 1 + rs * (k4 + rs * (k5 + rs * k6))
        d = a / np.where(b == 0, 1.0, b)
        t = self.tangential
        xd = xp * d + (rs + 2 * xp * xp) * self.p2 + t * xp * yp * self.p1
        yd = yp * d + (rs + 2 * yp * yp) * self.p1 + t * xp * yp * self.p2
        return xd + self.codx, yd + self.cody, rs <= self.metric_radius ** 2

    def project(self, X, distort: bool = True):
        """Camera points ``(..., 3)`` -> pixel ``u, v (...)`` and validity (z > 0, in radius)."""
        X = np.asarray(X, np.float64)
        z = X[..., 2]
        ok = z > 0
        zs = np.where(ok, z, 1.0)
        x, y = X[..., 0] / zs, X[..., 1] / zs
        if distort:
            x, y, inside = self.distort(x, y)
            ok &= inside
        return x * self.fx + self.cx, y * self.fy + self.cy, ok

    def unproject(self, u, v, iterations: int = 20):
        """Pixels ``(...)`` -> ideal normalised ray ``x, y (...)`` (z = 1) and validity.

        Inverts :meth:`distort` by Newton's method (numerical Jacobian, float64), keeping the
        best iterate; valid where the reprojection error is below 1e-3 px and inside the
        metric radius.
        """
        u = np.asarray(u, np.float64)
        v = np.asarray(v, np.float64)
        xd = (u - self.cx) / self.fx
        yd = (v - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        best_x, best_y = x.copy(), y.copy()
        best_err = np.full(u.shape, np.inf)
        h = 1e-7
        for _ in range(iterations):
            px, py, _ = self.distort(x, y)
            ex, ey = xd - px, yd - py
            err = (ex * self.fx) ** 2 + (ey * self.fy) ** 2
            better = err < best_err
            best_err = np.where(better, err, best_err)
            best_x = np.where(better, x, best_x)
            best_y = np.where(better, y, best_y)
            if np.all(best_err < 1e-12):
                break
            ax, ay, _ = self.distort(x + h, y)
            bx, by, _ = self.distort(x, y + h)
            j00, j10 = (ax - px) / h, (ay - py) / h
            j01, j11 = (bx - px) / h, (by - py) / h
            det = j00 * j11 - j01 * j10
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            # a Newton step where the last one helped, else halfway back to the best point
            x = np.where(better, x + (j11 * ex - j01 * ey) / det, 0.5 * (x + best_x))
            y = np.where(better, y + (-j10 * ex + j00 * ey) / det, 0.5 * (y + best_y))
        _, _, inside = self.distort(best_x, best_y)
        return best_x, best_y, (best_err < 1e-6) & inside

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "k": list(self.k), "p1": self.p1, "p2": self.p2,
                "codx": self.codx, "cody": self.cody, "metric_radius": self.metric_radius}


@dataclass(frozen=True)
class AzureCalibration:
    """Mode-specific depth and color cameras and the depth->color transform
    (``X_color = R @ X_depth + t``, metres)."""

    depth: CameraModel
    color: CameraModel
    R: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)
    depth_mode: str = ""
    color_resolution: str = ""

    @classmethod
    def from_json(cls, text, depth_mode: str, color_resolution: str, path=None):
        """Parse ``calibration.json`` (str, bytes or dict) for the given modes, e.g.
        ``("NFOV_UNBINNED", "720P")``. Raises :class:`InputError` naming ``path``."""
        try:
            data = json.loads(text) if isinstance(text, (str, bytes, bytearray)) else text
            cams = {c["Location"]: c for c in data["CalibrationInformation"]["Cameras"]}
            raw_d = cams["CALIBRATION_CameraLocationD0"]
            raw_c = cams["CALIBRATION_CameraLocationPV0"]
        except (ValueError, KeyError, TypeError) as err:
            raise InputError(f"unreadable Azure Kinect calibration ({type(err).__name__}: "
                             f"{err})", path) from None
        if depth_mode not in DEPTH_MODES:
            raise InputError(f"unsupported Azure Kinect depth mode {depth_mode!r}", path)
        if color_resolution not in COLOR_RESOLUTIONS:
            raise InputError(f"unsupported Azure Kinect color resolution {color_resolution!r}",
                             path)
        d_params, d_size, d_radius, d_tan = _raw_camera(raw_d, path)
        c_params, c_size, c_radius, c_tan = _raw_camera(raw_c, path)
        if d_size != (1024, 1024):
            raise InputError(f"unexpected depth sensor size {d_size}, expected 1024x1024", path)
        depth = _mode_camera(d_params, *DEPTH_MODES[depth_mode], d_radius, d_tan)
        sw, sh = c_size
        if sw * 9 // 16 == sh:  # legacy 16:9 calibration -> 4:3, still unitised
            d = _mode_params(c_params, (4096, 2304), (0, -384), (4096, 3072), pixelized=False)
            c_params = d
        elif sw * 3 // 4 != sh:
            raise InputError(f"unexpected color sensor size {c_size}", path)
        color = _mode_camera(c_params, *COLOR_RESOLUTIONS[color_resolution], c_radius, c_tan)
        Rd, td = _rt(raw_d, path)
        Rc, tc = _rt(raw_c, path)
        R = Rc @ Rd.T
        t = tc - R @ td
        return cls(depth, color, R, t, depth_mode, color_resolution)

    def to_dict(self) -> dict:
        return {"depth": self.depth.to_dict(), "color": self.color.to_dict(),
                "R_depth_to_color": self.R.tolist(), "t_depth_to_color_m": self.t.tolist(),
                "depth_mode": self.depth_mode, "color_resolution": self.color_resolution}


def _raw_camera(cam: dict, path):
    try:
        intr = cam["Intrinsics"]
        model = intr["ModelType"]
        params = [float(p) for p in intr["ModelParameters"]]
        size = (int(cam["SensorWidth"]), int(cam["SensorHeight"]))
        radius = float(cam.get("MetricRadius", 0.0))
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"unreadable Azure Kinect camera calibration ({err})", path) from None
    if model not in _MODELS:
        raise InputError(f"unsupported lens model {model!r}", path)
    if len(params) < 14:
        raise InputError(f"expected 14 lens parameters, got {len(params)}", path)
    if radius <= 1e-4:  # the SDK's default when calibration did not estimate it
        radius = 1.7
    return params[:14], size, radius, _MODELS[model]


def _mode_params(p, binned, crop, out, pixelized: bool):
    cx = p[0] * binned[0] - crop[0]
    cy = p[1] * binned[1] - crop[1]
    fx = p[2] * binned[0]
    fy = p[3] * binned[1]
    q = list(p)
    if pixelized:  # unitised, 0-cornered -> pixels, 0-centred (OpenCV)
        q[0], q[1], q[2], q[3] = cx - 0.5, cy - 0.5, fx, fy
    else:
        q[0], q[1], q[2], q[3] = cx / out[0], cy / out[1], fx / out[0], fy / out[1]
    return q


def _mode_camera(p, binned, crop, out, radius, tangential) -> CameraModel:
    q = _mode_params(p, binned, crop, out, pixelized=True)
    return CameraModel(width=out[0], height=out[1], fx=q[2], fy=q[3], cx=q[0], cy=q[1],
                       k=tuple(q[4:10]), codx=q[10], cody=q[11], p2=q[12], p1=q[13],
                       metric_radius=radius, tangential=tangential)


def _rt(cam: dict, path):
    try:
        R = np.asarray(cam["Rt"]["Rotation"], np.float64).reshape(3, 3)
        t = np.asarray(cam["Rt"]["Translation"], np.float64).reshape(3)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"unreadable Azure Kinect extrinsics ({err})", path) from None
    return R, t


class DepthRegistration:
    """Depth image of the depth camera -> depth in the (undistorted) color camera.

    ``calib``: :class:`AzureCalibration`; ``undistort``: output in the pinhole camera ``K``
    (color images must then go through :meth:`undistort_color`). Rays of all depth pixels and
    the color undistortion map are computed once here.
    """

    def __init__(self, calib: AzureCalibration, undistort: bool = True):
        self.calib = calib
        self.undistort = undistort
        d, c = calib.depth, calib.color
        vv, uu = np.mgrid[0:d.height, 0:d.width]
        x, y, ok = d.unproject(uu.ravel(), vv.ravel())
        self.ray_x, self.ray_y, self.ray_ok = x, y, ok
        # footprint of each depth pixel in color pixels: the spacing of neighbouring rays
        # (wide-angle depth lenses spread rays apart towards the image edges)
        gx = self.ray_x.reshape(d.height, d.width)
        gy = self.ray_y.reshape(d.height, d.width)
        spread = np.zeros_like(gx)
        for axis in (0, 1):
            for g, f in ((gx, c.fx), (gy, c.fy)):
                step = np.abs(np.diff(g, axis=axis)) * f
                pad = [(0, 0), (0, 0)]
                pad[axis] = (1, 0)
                before = np.pad(step, pad, mode="edge")
                pad[axis] = (0, 1)
                after = np.pad(step, pad, mode="edge")
                spread = np.maximum(spread, np.maximum(before, after))
        foot = np.ceil(spread * 1.02).clip(1, 12).astype(np.int64).ravel()
        self.footprint = foot  # (Hd*Wd,) splat size per depth pixel
        self.splat = int(foot[ok].max()) if ok.any() else 1
        self._sizes = [int(s) for s in np.unique(foot[ok])]
        self.K = c.K
        self._map = None
        if undistort:
            cv, cu = np.mgrid[0:c.height, 0:c.width].astype(np.float64)
            xd, yd, inside = c.distort((cu - c.cx) / c.fx, (cv - c.cy) / c.fy)
            mx = (xd * c.fx + c.cx).astype(np.float32)
            my = (yd * c.fy + c.cy).astype(np.float32)
            mx[~inside] = -1e4  # outside the lens model: black
            my[~inside] = -1e4
            self._map = (mx, my)

    def undistort_color(self, rgb: np.ndarray) -> np.ndarray:
        """Raw color ``(H,W,3) uint8`` -> the pinhole camera ``K`` (bilinear), or unchanged."""
        if self._map is None:
            return rgb
        import cv2

        return cv2.remap(rgb, self._map[0], self._map[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def __call__(self, depth_mm: np.ndarray) -> np.ndarray:
        """Depth ``(Hd,Wd) uint16`` mm of the depth camera -> ``(Hc,Wc) float32`` metres, the
        camera-z of the nearest surface per color pixel, 0 where nothing lands."""
        c = self.calib.color
        z = depth_mm.reshape(-1).astype(np.float64) * 1e-3
        m = self.ray_ok & (z > 0)
        z = z[m]
        X = np.stack([self.ray_x[m] * z, self.ray_y[m] * z, z], -1)
        Xc = X @ self.calib.R.T + self.calib.t
        u, v, ok = c.project(Xc, distort=not self.undistort)
        zc = Xc[:, 2][ok]
        u, v = u[ok], v[ok]
        foot = self.footprint[m][ok]
        out = np.full(c.height * c.width, np.inf, np.float64)
        for s in self._sizes:
            g = foot == s
            u0 = np.rint(u[g] - (s - 1) / 2).astype(np.int64)
            v0 = np.rint(v[g] - (s - 1) / 2).astype(np.int64)
            zg = zc[g]
            for dv in range(s):
                vi = v0 + dv
                okv = (vi >= 0) & (vi < c.height)
                for du in range(s):
                    ui = u0 + du
                    sel = okv & (ui >= 0) & (ui < c.width)
                    np.minimum.at(out, vi[sel] * c.width + ui[sel], zg[sel])
        out[np.isinf(out)] = 0.0
        return out.reshape(c.height, c.width).astype(np.float32)


def _tag(meta: dict, key: str):
    for k, v in meta.items():
        if k.upper() == key:
            return v
    return None


class AzureKinectStream(RGBDStream):
    """An Azure Kinect recording as RGBD frames in the color camera (see module docstring).

    Attributes besides :class:`RGBDStream`'s: ``calibration`` (:class:`AzureCalibration`),
    ``registration`` (:class:`DepthRegistration`), ``color_mode``, ``depth_mode``,
    ``dropped`` (captures without a partner, counted while iterating).
    """

    format_name = "azure-kinect"

    def __init__(self, path, undistort: bool = True):
        import av

        self.path = Path(path)
        try:
            container = av.open(str(self.path))
        except (av.error.FFmpegError, UnicodeDecodeError) as err:
            raise InputError(f"not a readable Matroska file ({err})", self.path) from None
        try:
            if "matroska" not in container.format.name:
                raise InputError(f"not a Matroska file ({container.format.name})", self.path)
            color = depth = calib_stream = None
            for s in container.streams:
                if s.type == "video" and _tag(s.metadata, "K4A_COLOR_TRACK") is not None:
                    color = s
                elif s.type == "video" and _tag(s.metadata, "K4A_DEPTH_TRACK") is not None:
                    depth = s
                elif s.type == "attachment" and (
                        _tag(s.metadata, "K4A_CALIBRATION_FILE") is not None
                        or s.metadata.get("filename") == "calibration.json"):
                    calib_stream = s
            if color is None or depth is None:
                missing = " and ".join(n for n, s in (("K4A_COLOR_TRACK", color),
                                                      ("K4A_DEPTH_TRACK", depth)) if s is None)
                raise InputError(f"not an Azure Kinect RGBD recording: no track tagged "
                                 f"{missing}", self.path)
            dcc = depth.codec_context
            if dcc.codec_tag != "b16g":
                raise InputError(f"depth track has FourCC {dcc.codec_tag!r}, expected 'b16g'",
                                 self.path)
            self.depth_mode = _tag(depth.metadata, "K4A_DEPTH_MODE") or _depth_mode_for(
                dcc.width, dcc.height)
            cmode = _tag(color.metadata, "K4A_COLOR_MODE") or ""
            self.color_mode = cmode
            resolution = cmode.split("_")[-1] if cmode else _color_res_for(
                color.codec_context.height)
            if self.depth_mode not in DEPTH_MODES or (dcc.width, dcc.height) != \
                    DEPTH_MODES[self.depth_mode][2]:
                raise InputError(f"depth track is {dcc.width}x{dcc.height}, which does not "
                                 f"match depth mode {self.depth_mode!r}", self.path)
            if resolution not in COLOR_RESOLUTIONS or (
                    color.codec_context.width, color.codec_context.height) != \
                    COLOR_RESOLUTIONS[resolution][2]:
                raise InputError(f"color track is {color.codec_context.width}x"
                                 f"{color.codec_context.height}, which does not match color "
                                 f"mode {cmode!r}", self.path)
            calib_bytes = None
            if calib_stream is not None and hasattr(calib_stream, "data"):
                calib_bytes = calib_stream.data
            if calib_bytes is None:
                from vfa.data.readers.matroska import read_attachments

                calib_bytes = read_attachments(self.path).get("calibration.json")
            if not calib_bytes:
                raise InputError("no calibration.json attachment in the recording", self.path)
            rate = color.average_rate or color.guessed_rate
            self.fps = float(rate) if rate else 30.0
            delay = _tag(container.metadata, "K4A_DEPTH_DELAY_NS")
            self.depth_delay_s = float(delay) * 1e-9 if delay else 0.0
            self._color_index, self._depth_index = color.index, depth.index
        finally:
            container.close()
        self.calibration = AzureCalibration.from_json(calib_bytes, self.depth_mode, resolution,
                                                      self.path)
        self.registration = DepthRegistration(self.calibration, undistort=undistort)
        self.K = self.registration.K
        self.size = (self.calibration.color.width, self.calibration.color.height)
        self.n_frames = None
        self.dropped = 0
        self._last_time = 0.0

    def _raw(self):
        import av

        container = av.open(str(self.path))
        try:
            cs = container.streams[self._color_index]
            ds = container.streams[self._depth_index]
            dw, dh = ds.codec_context.width, ds.codec_context.height
            tol = 0.5 / self.fps
            pend_c: deque = deque()
            pend_d: deque = deque()
            n_good = 0
            t0 = None
            self.dropped = 0
            packets = container.demux(cs, ds)
            while True:
                try:
                    packet = next(packets)
                except StopIteration:
                    break
                except av.error.FFmpegError as err:
                    warn_stopped(self.path, n_good, err)
                    break
                if packet.size == 0 or packet.pts is None:
                    continue
                t = float(packet.pts * packet.time_base)
                if packet.stream.index == cs.index:
                    pend_c.append((t, packet))
                else:
                    pend_d.append((t - self.depth_delay_s, packet))
                while pend_c and pend_d:
                    (tc, pc), (td, pd) = pend_c[0], pend_d[0]
                    if abs(tc - td) > tol:  # a capture with only one image: drop it
                        (pend_c if tc < td else pend_d).popleft()
                        self.dropped += 1
                        continue
                    pend_c.popleft()
                    pend_d.popleft()
                    try:
                        mm = decode_depth_b16g(bytes(pd), dw, dh)
                    except ValueError as err:
                        warn_stopped(self.path, n_good, err)
                        return
                    try:
                        frames = cs.codec_context.decode(pc)
                    except av.error.FFmpegError as err:
                        warn_stopped(self.path, n_good, err)
                        return
                    if not frames:
                        continue
                    rgb = frames[-1].to_ndarray(format="rgb24")
                    t0 = tc if t0 is None else t0
                    n_good += 1
                    self._last_time = tc - t0
                    yield (self.registration.undistort_color(rgb), self.registration(mm),
                           tc - t0)
                for q in (pend_c, pend_d):  # a track that stopped: bounded memory
                    while len(q) > 64:
                        q.popleft()
                        self.dropped += 1
            self.dropped += len(pend_c) + len(pend_d)
            # a file cut short still carries the recording's duration in its header
            t_last = (t0 or 0.0) + (n_good and self._last_time)
            if container.duration and n_good and \
                    container.duration / 1e6 - t_last > 3.0 / self.fps:
                warn_stopped(self.path, n_good, f"the recording lasts "
                             f"{container.duration / 1e6:.2f} s but data ends at {t_last:.2f} s")
        finally:
            container.close()


def _depth_mode_for(w: int, h: int) -> str:
    for name, (_, _, out) in DEPTH_MODES.items():
        if out == (w, h):
            return name
    return f"{w}x{h}"


def _color_res_for(h: int) -> str:
    return f"{h}P"


def decode_depth_b16g(raw: bytes, width: int, height: int) -> np.ndarray:
    """One ``b16g`` depth image (16-bit big-endian mm) -> ``(H,W) uint16`` native order."""
    if len(raw) != width * height * 2:
        raise ValueError(f"depth image of {len(raw)} bytes, expected {width * height * 2}")
    return np.frombuffer(raw, dtype=">u2").reshape(height, width).astype(np.uint16)
