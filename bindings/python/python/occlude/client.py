"""``occlude.Client``: stream depth frames to ``occlude serve --ingest`` and receive the
shared map's sector meshes, in pure Python (stdlib sockets + numpy).

The wire format is the device family of the viewer protocol
(``crates/occlude-serve/PROTOCOL.md``, "Ingest"): a 12-byte header (``OCCL``, version 1,
type, flags, payload length), little-endian payloads, one binary WebSocket message each.
Depth goes uncompressed (the protocol's compression 0); the server takes up to 16 MiB
per message.

    with occlude.Client("ws://127.0.0.1:8765", token) as c:
        c.send_intrinsics(640, 480, fx, fy, cx, cy)
        c.send_depth(depth_u16, world_from_camera, depth_scale=0.001)
        for ev in c.events(timeout=1.0): ...
"""

from __future__ import annotations

import base64
import os
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import Iterator, List, Optional, Tuple
from urllib.parse import urlsplit

import numpy as np

_MAGIC = b"OCCL"
_VERSION = 1
_HELLO, _SNAPSHOT_BEGIN, _SECTOR_MESH, _SECTOR_REMOVED, _CAMERA_POSE, _SNAPSHOT_END = 1, 2, 3, 4, 5, 6
_DEVICE_HELLO, _INTRINSICS, _DEPTH_FRAME, _POINT_CLOUD = 32, 33, 34, 35
_WELCOME, _ACK, _MESHED = 40, 41, 42
_ACK_STATUS = {0: "fused", 1: "dropped", 2: "rejected"}


class ClientError(Exception):
    """The server refused the connection or closed it (``code``, ``reason``)."""

    def __init__(self, message: str, code: Optional[int] = None, reason: str = ""):
        super().__init__(message)
        self.code = code
        self.reason = reason


@dataclass
class SectorMesh:
    """One sector's latest mesh (``positions`` Vx3 float32 metres, ``normals`` Vx3
    float32, ``indices`` Ix3 uint32)."""

    key: Tuple[int, int, int]
    version: int
    positions: np.ndarray
    normals: np.ndarray
    indices: np.ndarray


@dataclass
class SectorRemoved:
    key: Tuple[int, int, int]
    version: int


@dataclass
class FrameAck:
    frame_id: int
    camera_id: int
    status: str  # "fused", "dropped" (replaced by a newer frame) or "rejected"


@dataclass
class FrameMeshed:
    """Meshes built after this frame was fused have been received."""

    camera_id: int
    frame_id: int
    sent_unix_us: int
    latency_ms: float = field(default=0.0)


def _message(ty: int, payload: bytes) -> bytes:
    return _MAGIC + struct.pack("<HBBI", _VERSION, ty, 0, len(payload)) + payload


class _WebSocket:
    """A minimal RFC 6455 client: one connection, binary messages, masked frames."""

    def __init__(self, host: str, port: int, path: str, timeout: float):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        key = base64.b64encode(os.urandom(16)).decode()
        req = (
            f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )
        self.sock.sendall(req.encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ClientError("the server closed the connection during the handshake")
            self.buf += chunk
            if len(self.buf) > 16384:
                raise ClientError("handshake answer too long")
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        status = head.split(b"\r\n", 1)[0].decode(errors="replace")
        if " 101 " not in status + " ":
            raise ClientError(f"WebSocket handshake refused: {status}")

    def _read_exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self.buf)))
            if not chunk:
                raise ClientError("connection closed", code=1006)
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def send(self, data: bytes, opcode: int = 2) -> None:
        n = len(data)
        if n < 126:
            head = struct.pack("!BB", 0x80 | opcode, 0x80 | n)
        elif n < 1 << 16:
            head = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, n)
        else:
            head = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, n)
        mask = os.urandom(4)
        m = np.frombuffer(mask * ((n + 3) // 4), dtype=np.uint8)[:n]
        masked = (np.frombuffer(data, dtype=np.uint8) ^ m).tobytes()
        self.sock.sendall(head + mask + masked)

    def recv(self, timeout: Optional[float]) -> Optional[bytes]:
        """The next binary message, or None when ``timeout`` passes first."""
        self.sock.settimeout(timeout)
        message = b""
        while True:
            try:
                b0, b1 = self._read_exact(2)
            except (socket.timeout, BlockingIOError):
                return None
            self.sock.settimeout(30.0)  # the rest of a started frame must follow
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", self._read_exact(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", self._read_exact(8))
            if n > 64 << 20:
                raise ClientError(f"server frame of {n} bytes is over 64 MiB")
            payload = self._read_exact(n)
            opcode = b0 & 0x0F
            if opcode == 8:
                code = struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else None
                reason = payload[2:].decode(errors="replace")
                raise ClientError(f"the server closed the connection: {code} {reason}", code, reason)
            if opcode == 9:
                self.send(payload, opcode=10)
                continue
            if opcode in (0, 1, 2):
                message += payload
                if b0 & 0x80:
                    return message
            self.sock.settimeout(timeout)

    def close(self) -> None:
        try:
            self.send(struct.pack("!H", 1000), opcode=8)
        except OSError:
            pass
        self.sock.close()


class Client:
    """A device connection to ``occlude serve --ingest`` (``url`` = ``ws://HOST:PORT``).

    ``camera_id`` is the id the server gave this device's frames. Everything the server
    sends (sector meshes, removals, acks, latency markers) comes out of :meth:`events`.
    """

    def __init__(self, url: str, token: str, timeout: float = 10.0):
        u = urlsplit(url)
        if u.scheme != "ws" or not u.hostname or not u.port:
            raise ValueError(f"url must be ws://HOST:PORT, got {url!r}")
        self._ws = _WebSocket(u.hostname, u.port, "/ingest", timeout)
        self._ws.send(_message(_DEVICE_HELLO, token.encode()))
        self._shape: Optional[Tuple[int, int]] = None
        self._next_id = 0
        self.sectors: dict = {}
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            m = self._ws.recv(max(left, 0.001)) if left > 0 else None
            if m is None:
                raise ClientError("no DeviceWelcome from the server")
            ty, p = self._split(m)
            if ty == _WELCOME:
                self.session, self.camera_id, self.max_message = struct.unpack("<QII", p)
                break

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._ws.close()

    @staticmethod
    def _split(m: bytes) -> Tuple[int, bytes]:
        if len(m) < 12 or m[:4] != _MAGIC:
            raise ClientError("malformed message from the server")
        version, ty, _flags, n = struct.unpack("<HBBI", m[4:12])
        if version != _VERSION or n != len(m) - 12:
            raise ClientError(f"unsupported or malformed message (version {version})")
        return ty, m[12:]

    def send_intrinsics(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> None:
        """Intrinsics (pixel centres at integer coordinates) of the frames that follow."""
        self._shape = (int(height), int(width))
        self._ws.send(_message(_INTRINSICS, struct.pack("<II4f", width, height, fx, fy, cx, cy)))

    def send_depth(
        self,
        depth: np.ndarray,
        world_from_camera: np.ndarray,
        depth_scale: Optional[float] = None,
        timestamp: Optional[float] = None,
        frame_id: Optional[int] = None,
    ) -> int:
        """Send one HxW depth image (``uint16`` with ``depth_scale`` metres per unit, or
        ``float32`` metres) and its 4x4 ``world_from_camera``. Returns the frame id."""
        depth = np.asarray(depth)
        if self._shape is None:
            raise ValueError("send_intrinsics first")
        if depth.shape != self._shape:
            raise ValueError(f"depth is {depth.shape}, the intrinsics say {self._shape}")
        pose = np.asarray(world_from_camera, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError("world_from_camera must be a finite 4x4 matrix")
        if depth.dtype == np.uint16:
            if depth_scale is None or not depth_scale > 0:
                raise ValueError("uint16 depth needs depth_scale > 0 (metres per unit)")
            fmt, scale, data = 1, float(depth_scale), depth.astype("<u2", copy=False).tobytes()
        elif depth.dtype == np.float32:
            fmt, scale, data = 2, 0.0, depth.astype("<f4", copy=False).tobytes()
        else:
            raise TypeError(f"depth must be uint16 or float32, not {depth.dtype}")
        if frame_id is None:
            frame_id = self._next_id
        self._next_id = frame_id + 1
        h, w = self._shape
        ts = time.monotonic() if timestamp is None else float(timestamp)
        payload = (
            struct.pack("<QdQ", frame_id, ts, time.time_ns() // 1000)
            + pose.astype("<f8").tobytes()  # row-major
            + struct.pack("<BBxxfIII", fmt, 0, scale, w, h, len(data))
            + data
        )
        self._ws.send(_message(_DEPTH_FRAME, payload))
        return frame_id

    def send_points(self, points: np.ndarray, origin, timestamp: Optional[float] = None) -> int:
        """Send an Nx3 point cloud (world frame, metres) seen from ``origin``."""
        pts = np.ascontiguousarray(points, dtype="<f4")
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError("points must be Nx3")
        frame_id = self._next_id
        self._next_id += 1
        ts = time.monotonic() if timestamp is None else float(timestamp)
        o = [float(v) for v in origin]
        payload = struct.pack("<QdQ3fI", frame_id, ts, time.time_ns() // 1000, *o, len(pts)) + pts.tobytes()
        self._ws.send(_message(_POINT_CLOUD, payload))
        return frame_id

    def events(self, timeout: float = 0.0) -> Iterator[object]:
        """Everything the server sent, waiting at most ``timeout`` seconds for the first
        message and not at all after it. Sector meshes are also kept in ``self.sectors``."""
        wait: Optional[float] = max(timeout, 0.001)
        while True:
            m = self._ws.recv(wait)
            if m is None:
                return
            wait = 0.001
            ev = self._decode(m)
            if ev is not None:
                yield ev

    def _decode(self, m: bytes):
        ty, p = self._split(m)
        if ty == _SECTOR_MESH:
            kx, ky, kz, version, _lod, nv, ni = struct.unpack_from("<3iQB3xII", p)
            pos_off = 12 + 8 + 4 + 4 + 4 + 24  # key, version, lod, counts, bounds
            positions = np.frombuffer(p, dtype="<f4", count=3 * nv, offset=pos_off).reshape(nv, 3)
            n_off = pos_off + 12 * nv
            normals = np.frombuffer(p, dtype=np.int8, count=3 * nv, offset=n_off).reshape(nv, 3) / 127.0
            i_off = n_off + ((3 * nv + 3) & ~3)
            indices = np.frombuffer(p, dtype="<u4", count=ni, offset=i_off).reshape(-1, 3)
            ev = SectorMesh((kx, ky, kz), version, positions, normals.astype(np.float32), indices)
            self.sectors[ev.key] = ev
            return ev
        if ty == _SECTOR_REMOVED:
            kx, ky, kz, version = struct.unpack("<3iQ", p)
            self.sectors.pop((kx, ky, kz), None)
            return SectorRemoved((kx, ky, kz), version)
        if ty == _ACK:
            frame_id, camera_id, status = struct.unpack("<QIB3x", p)
            return FrameAck(frame_id, camera_id, _ACK_STATUS.get(status, str(status)))
        if ty == _MESHED:
            camera_id, _r, frame_id, sent = struct.unpack("<IIQQ", p)
            return FrameMeshed(camera_id, frame_id, sent, (time.time_ns() // 1000 - sent) / 1e3)
        return None  # Hello, snapshot bounds, camera poses: nothing to hand out


__all__: List[str] = ["Client", "ClientError", "SectorMesh", "SectorRemoved", "FrameAck", "FrameMeshed"]
