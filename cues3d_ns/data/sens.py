"""ScanNet's ``.sens`` RGB-D stream (version 4), read and written with numpy, OpenCV and zlib only.

The layout is the one of ScanNet's ``SensReader`` (``SensReader/python/SensorData.py`` and the C++
``sensorData.h``), all little-endian, fields packed without padding::

    uint32 version (4) | uint64 n + n bytes sensor name
    float32[16] intrinsic_color | extrinsic_color | intrinsic_depth | extrinsic_depth   (row-major 4x4)
    int32 color compression (-1 unknown, 0 raw, 1 png, 2 jpeg) | int32 depth compression (-1 unknown,
    0 raw_ushort, 1 zlib_ushort, 2 occi_ushort)
    uint32 color_width, color_height, depth_width, depth_height | float32 depth_shift | uint64 frame count
    per frame: float32[16] camera_to_world (OpenCV axes, row-major) | uint64 timestamp_color, timestamp_depth,
               color_size_bytes, depth_size_bytes | color bytes | depth bytes

ScanNet stores JPEG colour (1296x968) and zlib-compressed uint16 depth (640x480, ``depth_shift`` 1000: millimetres).
Lost tracking is a camera_to_world full of ``-inf``. Reading needs no SensReader export: :class:`SensFile` indexes
the frames once (a seek per frame, no payload read) and decodes one frame at a time, so a multi-GB stream is never
held in memory.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from cues3d_ns.io import safe_io

__all__ = ["SENS_VERSION", "COLOR_COMPRESSION", "DEPTH_COMPRESSION", "SensError", "SensHeader", "SensFile",
           "write_sens"]

SENS_VERSION = 4
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_FRAME_HEADER = struct.Struct("<16f4Q")  # camera_to_world, timestamp_color, timestamp_depth, color/depth sizes


class SensError(ValueError):
    """The file is not a readable ``.sens`` stream; the message names the file and the problem."""


@dataclass
class SensHeader:
    """The stream header: both cameras' calibration, the compression of each stream, image sizes."""

    intrinsic_color: np.ndarray  # (4, 4) float32, fx fy cx cy in pixels of the colour image
    intrinsic_depth: np.ndarray  # (4, 4) float32, of the depth image
    color_size: Tuple[int, int]  # (width, height)
    depth_size: Tuple[int, int]  # (width, height)
    extrinsic_color: np.ndarray = field(default_factory=lambda: np.eye(4, dtype=np.float32))
    extrinsic_depth: np.ndarray = field(default_factory=lambda: np.eye(4, dtype=np.float32))
    color_compression: str = "jpeg"
    depth_compression: str = "zlib_ushort"
    depth_shift: float = 1000.0  # raw depth value / depth_shift = metres
    sensor_name: str = "StructureSensor"
    num_frames: int = 0


def _code(table, name: str) -> int:
    return next(k for k, v in table.items() if v == name)


class SensFile:
    """A ``.sens`` file opened for random access: ``header``, ``len()``, and per frame ``pose``, ``color``,
    ``color_bytes``, ``depth``. Use as a context manager (or call :meth:`close`)."""

    def __init__(self, path: Union[str, Path]):
        self.path = Path(path)
        try:
            self._f: BinaryIO = open(self.path, "rb")
        except OSError as err:
            raise SensError(f"{self.path}: cannot open ({err.strerror})") from err
        try:
            self.header = self._read_header()
            self._index()
        except BaseException:
            self._f.close()
            raise

    # -------------------------------------------------------------------------------------------- parsing
    def _read(self, n: int, what: str) -> bytes:
        data = self._f.read(n)
        if len(data) != n:
            raise SensError(f"{self.path}: truncated ({what}: {len(data)} of {n} bytes)")
        return data

    def _read_header(self) -> SensHeader:
        (version,) = struct.unpack("<I", self._read(4, "version"))
        if version != SENS_VERSION:
            raise SensError(f"{self.path}: not a ScanNet .sens stream of version {SENS_VERSION} (first field {version})")
        (strlen,) = struct.unpack("<Q", self._read(8, "sensor name length"))
        if strlen > 4096:
            raise SensError(f"{self.path}: corrupt header (sensor name of {strlen} bytes)")
        name = self._read(strlen, "sensor name").decode("utf-8", errors="replace")
        mats = np.frombuffer(self._read(4 * 64, "calibration"), dtype="<f4").astype(np.float32).reshape(4, 4, 4)
        ccomp, dcomp, cw, ch, dw, dh, shift, n = struct.unpack("<iiIIIIfQ", self._read(36, "stream description"))
        if ccomp not in COLOR_COMPRESSION or dcomp not in DEPTH_COMPRESSION:
            raise SensError(f"{self.path}: unknown compression codes (colour {ccomp}, depth {dcomp})")
        return SensHeader(intrinsic_color=mats[0], extrinsic_color=mats[1], intrinsic_depth=mats[2],
                          extrinsic_depth=mats[3], color_size=(cw, ch), depth_size=(dw, dh),
                          color_compression=COLOR_COMPRESSION[ccomp], depth_compression=DEPTH_COMPRESSION[dcomp],
                          depth_shift=float(shift), sensor_name=name, num_frames=int(n))

    def _index(self) -> None:
        """Frame headers and payload offsets; payloads are skipped (seek), and their extent checked."""
        size = self.path.stat().st_size
        n = self.header.num_frames
        self._poses = np.zeros((n, 4, 4), np.float32)
        self._timestamps = np.zeros((n, 2), np.uint64)
        self._spans: List[Tuple[int, int, int]] = []  # (colour offset, colour bytes, depth bytes)
        for i in range(n):
            values = _FRAME_HEADER.unpack(self._read(_FRAME_HEADER.size, f"header of frame {i}"))
            self._poses[i] = np.asarray(values[:16], np.float32).reshape(4, 4)
            self._timestamps[i] = values[16:18]
            csize, dsize = int(values[18]), int(values[19])
            start = self._f.tell()
            if start + csize + dsize > size:
                raise SensError(f"{self.path}: truncated (frame {i} of {n} needs {csize + dsize} bytes, "
                                f"{size - start} left)")
            self._spans.append((start, csize, dsize))
            self._f.seek(csize + dsize, 1)

    # -------------------------------------------------------------------------------------------- access
    def __len__(self) -> int:
        return self.header.num_frames

    def pose(self, i: int) -> np.ndarray:
        """Camera-to-world (4, 4) float32, OpenCV axes; all ``-inf`` where tracking was lost."""
        return self._poses[i].copy()

    def timestamps(self, i: int) -> Tuple[int, int]:
        return int(self._timestamps[i, 0]), int(self._timestamps[i, 1])

    def color_bytes(self, i: int) -> bytes:
        """The colour payload as stored (a JPEG file's bytes for ScanNet)."""
        start, csize, _ = self._spans[i]
        self._f.seek(start)
        return self._read(csize, f"colour of frame {i}")

    def depth_bytes(self, i: int) -> bytes:
        start, csize, dsize = self._spans[i]
        self._f.seek(start + csize)
        return self._read(dsize, f"depth of frame {i}")

    def color(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 BGR (OpenCV's order)."""
        data, comp = self.color_bytes(i), self.header.color_compression
        w, h = self.header.color_size
        if comp == "raw":
            if len(data) != w * h * 3:
                raise SensError(f"{self.path}: frame {i}: raw colour of {len(data)} bytes, expected {w}x{h}x3")
            return np.frombuffer(data, np.uint8).reshape(h, w, 3)[..., ::-1].copy()  # stored RGB
        if comp not in ("jpeg", "png"):
            raise SensError(f"{self.path}: colour compression {comp!r} is not supported (raw, png, jpeg)")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise SensError(f"{self.path}: frame {i}: colour does not decode as {comp}")
        return img

    def depth(self, i: int) -> np.ndarray:
        """(H, W) uint16 raw depth (metres = value / ``header.depth_shift``; 0 = invalid)."""
        data, comp = self.depth_bytes(i), self.header.depth_compression
        w, h = self.header.depth_size
        if comp == "zlib_ushort":
            try:
                data = zlib.decompress(data)
            except zlib.error as err:
                raise SensError(f"{self.path}: frame {i}: depth does not decompress ({err})") from err
        elif comp != "raw_ushort":
            raise SensError(f"{self.path}: depth compression {comp!r} is not supported (raw_ushort, zlib_ushort)")
        if len(data) != w * h * 2:
            raise SensError(f"{self.path}: frame {i}: depth of {len(data)} bytes, expected {w}x{h} uint16")
        return np.frombuffer(data, dtype="<u2").reshape(h, w).astype(np.uint16)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "SensFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_sens(path: Union[str, Path], header: SensHeader, poses: Sequence[np.ndarray],
               colors: Sequence[Union[np.ndarray, bytes]], depths: Sequence[np.ndarray],
               timestamps: Optional[Sequence[Tuple[int, int]]] = None, jpeg_quality: int = 95,
               zlib_level: int = 6) -> Path:
    """Write a ``.sens`` stream (JPEG colour, zlib uint16 depth, as ScanNet's), atomically.

    Args:
        path: the output file (its folder is created).
        header: the stream header; must say jpeg colour and zlib_ushort depth; ``num_frames`` is taken from ``poses``.
        poses: per frame, the 4x4 camera-to-world matrix (OpenCV axes, as ScanNet).
        colors: per frame, a BGR uint8 image (encoded here) or already encoded JPEG bytes (written as they are).
        depths: per frame, uint16 depth of shape ``header.depth_size[::-1]`` (metres = value / ``header.depth_shift``;
            0 = invalid).
        timestamps: per frame, (colour, depth) timestamps; default ``i * 33333`` for both.
        jpeg_quality: JPEG quality of the images encoded here.
        zlib_level: zlib compression level of the depth.

    Raises:
        ValueError: the per-frame sequences differ in length, the header names other compressions, an image does
            not encode, or a depth image has the wrong dtype or shape.
    """
    path = Path(path)
    n = len(poses)
    if not (len(colors) == len(depths) == n):
        raise ValueError(f"{n} poses, {len(colors)} colour images, {len(depths)} depth images")
    if header.color_compression != "jpeg" or header.depth_compression != "zlib_ushort":
        raise ValueError("write_sens writes jpeg colour and zlib_ushort depth (ScanNet's)")
    name = header.sensor_name.encode("utf-8")
    chunks = [struct.pack("<IQ", SENS_VERSION, len(name)), name]
    for m in (header.intrinsic_color, header.extrinsic_color, header.intrinsic_depth, header.extrinsic_depth):
        chunks.append(np.asarray(m, "<f4").reshape(16).tobytes())
    chunks.append(struct.pack("<iiIIIIfQ", _code(COLOR_COMPRESSION, "jpeg"), _code(DEPTH_COMPRESSION, "zlib_ushort"),
                              *header.color_size, *header.depth_size, header.depth_shift, n))
    for i in range(n):
        color = colors[i]
        if not isinstance(color, (bytes, bytearray)):
            ok, enc = cv2.imencode(".jpg", np.asarray(color, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:
                raise ValueError(f"frame {i}: colour image does not encode as JPEG")
            color = enc.tobytes()
        depth = np.asarray(depths[i])
        if depth.dtype != np.uint16 or depth.shape != tuple(header.depth_size[::-1]):
            raise ValueError(f"frame {i}: depth must be uint16 of shape {header.depth_size[::-1]}, got "
                             f"{depth.dtype} {depth.shape}")
        dbytes = zlib.compress(depth.astype("<u2").tobytes(), zlib_level)
        ts = timestamps[i] if timestamps is not None else (i * 33333, i * 33333)
        chunks.append(_FRAME_HEADER.pack(*np.asarray(poses[i], np.float32).reshape(16).tolist(), int(ts[0]),
                                         int(ts[1]), len(color), len(dbytes)))
        chunks += [bytes(color), dbytes]
    path.parent.mkdir(parents=True, exist_ok=True)
    return safe_io.write_bytes(path, b"".join(chunks), "sens stream")  # atomic: never a half-written stream
