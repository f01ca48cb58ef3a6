"""python-can interface `hammer_tcp`: a CAN bus between processes over TCP (for tests on one
machine, where python-can's `virtual` reaches only its own process and `udp_multicast` needs
multicast). Channel "HOST:PORT". One node serves (`serve=True`, the board: it binds, port 0
picks a free one, `channel_info` names it); the others connect. The serving node relays every
frame to all other nodes, as a bus delivers it to everyone but the sender. No arbitration and
no bit timing: frames arrive in the order the hub sees them.

It lives with the simulated board, not in hal/: the board process serves the bus, and the
board must not import the host's rooms (the host's `can` backend reaches it by name through
python-can's entry point, like any other interface).

Wire record, 16 bytes: arbitration id u32, flags u8 (bit 0 extended id, bit 1 error frame,
bit 2 remote), dlc u8, two zero bytes, 8 data bytes (padded).
"""

from __future__ import annotations

import select
import socket
import struct
import threading
import time
from typing import Any

import can

_RECORD = struct.Struct("<IBB2x8s")


def _pack(msg: can.Message) -> bytes:
    flags = (1 if msg.is_extended_id else 0) | (2 if msg.is_error_frame else 0)
    flags |= 4 if msg.is_remote_frame else 0
    return _RECORD.pack(msg.arbitration_id, flags, msg.dlc, bytes(msg.data).ljust(8, b"\0"))


def _unpack(record: bytes) -> can.Message:
    can_id, flags, dlc, data = _RECORD.unpack(record)
    dlc = min(dlc, 8)
    return can.Message(
        arbitration_id=can_id,
        is_extended_id=bool(flags & 1),
        is_error_frame=bool(flags & 2),
        is_remote_frame=bool(flags & 4),
        dlc=dlc,
        data=data[:dlc],
        timestamp=time.time(),
    )


def _address(channel: str) -> tuple[str, int]:
    host, sep, port = str(channel).rpartition(":")
    if not sep or not port.isdigit():
        raise can.CanInitializationError(f"hammer_tcp channel {channel!r}: expected HOST:PORT")
    return host or "127.0.0.1", int(port)


class _Peer:
    def __init__(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.sock = sock
        self.buffer = bytearray()

    def records(self) -> list[bytes] | None:
        """Whole records read so far (None: the peer is gone)."""
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return []
        except OSError:
            return None
        if not data:
            return None
        self.buffer += data
        n = len(self.buffer) // _RECORD.size * _RECORD.size
        chunk = bytes(self.buffer[:n])
        del self.buffer[:n]
        return [chunk[k : k + _RECORD.size] for k in range(0, n, _RECORD.size)]

    def send(self, data: bytes) -> bool:
        try:
            self.sock.sendall(data)
        except OSError:
            return False
        return True


class TcpBus(can.BusABC):
    def __init__(self, channel: Any, serve: bool = False, **kwargs: Any) -> None:
        host, port = _address(channel)
        self._listener: socket.socket | None = None
        self._peers: list[_Peer] = []
        self._inbox: list[can.Message] = []
        # senders in several threads (a periodic heartbeat, a notifier's relay, the caller):
        # one record at a time on each socket
        self._lock = threading.Lock()
        if serve:
            self._listener = socket.create_server((host, port))
            self._listener.setblocking(False)
            bound = self._listener.getsockname()
            self.channel_info = f"{bound[0]}:{bound[1]}"
        else:
            try:
                sock = socket.create_connection((host, port), timeout=2.0)
            except OSError as err:
                raise can.CanInitializationError(f"hammer_tcp {channel}: {err}") from None
            self._peers.append(_Peer(sock))
            self.channel_info = f"{host}:{port}"
        super().__init__(channel=self.channel_info, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._listener is None and not self._peers:
            raise can.CanOperationError("hammer_tcp: the bus is gone")
        record = _pack(msg)
        with self._lock:
            self._peers = [peer for peer in self._peers if peer.send(record)]
        if self._listener is None and not self._peers:
            raise can.CanOperationError("hammer_tcp: the serving node is gone")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._inbox:
            socks = [peer.sock for peer in self._peers]
            if self._listener is not None:
                socks.append(self._listener)
            elif not self._peers:  # the serving node is gone: a dead bus is a silent one
                time.sleep(timeout or 0.0)  # (send raises, so a host finds out at once)
                return None, False
            wait = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            readable, _, _ = select.select(socks, [], [], wait)
            if not readable:
                return None, False
            self._read(readable)
        return self._inbox.pop(0), False

    def _read(self, readable: list[socket.socket]) -> None:
        if self._listener is not None and self._listener in readable:
            try:
                sock, _ = self._listener.accept()
            except BlockingIOError:
                pass
            else:
                with self._lock:
                    self._peers.append(_Peer(sock))
        for peer in [p for p in self._peers if p.sock in readable]:
            records = peer.records()
            if records is None:
                peer.sock.close()
                with self._lock:
                    if peer in self._peers:
                        self._peers.remove(peer)
                continue
            if self._listener is not None:  # the hub: everyone else hears it too
                with self._lock:
                    for other in [p for p in self._peers if p is not peer]:
                        other.send(b"".join(records))
            self._inbox += [_unpack(record) for record in records]

    def shutdown(self) -> None:
        with self._lock:
            for peer in self._peers:
                peer.sock.close()
            self._peers = []
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        super().shutdown()
