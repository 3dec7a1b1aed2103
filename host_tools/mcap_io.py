"""MCAP for python-can: the `/can` topic as a python-can MessageReader and MessageWriter.

Registered through python-can's `can.io.message_reader` / `can.io.message_writer`
entry points (pyproject.toml), so `python -m can.logger -f x.mcap`,
`python -m can.player x.mcap` and `python -m can.logconvert x.blf y.mcap` work.
The `/can` message shape (JSON schema) is defined here once; hil_sim's recorder
writes the same one.

A file whose writer was killed has no footer: the reader yields every complete
frame, then raises `McapLogError` naming the file and the byte offset where the
data ended, so a tool can report both what was read and where it stopped.
"""
from __future__ import annotations

import atexit

import base64
import binascii
import json
from pathlib import Path
from typing import Any, Iterator

import can
from can.io.generic import MessageReader, MessageWriter

CAN_TOPIC = "/can"
CAN_SCHEMA = {"type": "object", "title": "can.Frame", "properties": {
    "timestamp": {"type": "number", "description": "s"},
    "arbitration_id": {"type": "integer"}, "is_extended_id": {"type": "boolean"},
    "is_fd": {"type": "boolean"}, "bitrate_switch": {"type": "boolean"},
    "is_remote_frame": {"type": "boolean"}, "is_error_frame": {"type": "boolean"},
    "dlc": {"type": "integer"}, "data": {"type": "string", "contentEncoding": "base64"},
    "channel": {"type": "string"}}}
_B = ("false", "true")


class McapLogError(ValueError):
    """A damaged or foreign MCAP: names the file and the byte offset."""


def frame_json_bytes(msg: can.Message, channel: str | None = None) -> bytes:
    """The /can JSON of a frame, as the bytes a writer takes."""
    ch = channel if channel is not None else (msg.channel if msg.channel is not None else "")
    return fields_json_bytes(float(msg.timestamp), msg.arbitration_id, msg.is_extended_id, msg.is_fd,
                             bool(msg.bitrate_switch), msg.is_remote_frame, msg.is_error_frame, msg.dlc,
                             bytes(msg.data), ch)


def fields_json_bytes(t_s: float, arbitration_id: int, ext: bool, fd: bool, brs: bool, remote: bool, error: bool,
                      dlc: int, data: bytes, channel: str) -> bytes:
    """frame_json_bytes of a frame given as its fields (a recorder that keeps frames as rows; hand-formatted
    bytes: it runs for every frame of a recording)."""
    key = (arbitration_id, ext, fd, brs, remote, error, dlc, channel)
    parts = _PARTS.get(key)
    if parts is None:
        if len(_PARTS) >= 4096:
            _PARTS.clear()  # a bus of random IDs (a babbler, a fuzzer) does not grow it without bound
        parts = _PARTS[key] = frame_parts(arbitration_id, ext, fd, brs, remote, error, dlc, channel)
    return FRAME_FORMAT % (t_s, parts[0], binascii.b2a_base64(data, newline=False), parts[1])


def frame_parts(arbitration_id: int, ext: bool, fd: bool, brs: bool, remote: bool, error: bool, dlc: int,
                channel: str) -> tuple[bytes, bytes]:
    """The /can JSON around a frame's time and data, the same for every frame of its kind (made once per
    kind): FRAME_FORMAT % (t_s, first, base64 of the data, second) is the frame's message."""
    return ((',"arbitration_id":%d,"is_extended_id":%s,"is_fd":%s,"bitrate_switch":%s,"is_remote_frame":%s,'
             '"is_error_frame":%s,"dlc":%d,"data":"' % (arbitration_id, _B[ext], _B[fd], _B[brs], _B[remote],
                                                        _B[error], dlc)).encode(),
            ('","channel":%s}' % json.dumps(str(channel))).encode())


# %a of a float is its repr, as json writes it (the time: a Python float, never a numpy scalar)
FRAME_FORMAT = b'{"timestamp":%a%s%s%s'
_PARTS: dict[tuple, tuple[bytes, bytes]] = {}


def json_frame(data: bytes) -> can.Message:
    d = json.loads(data)
    return can.Message(timestamp=d["timestamp"], arbitration_id=d["arbitration_id"],
                       is_extended_id=d["is_extended_id"], is_fd=d.get("is_fd", False),
                       bitrate_switch=d.get("bitrate_switch", d.get("is_fd", False)),
                       is_remote_frame=d.get("is_remote_frame", False), is_error_frame=d.get("is_error_frame", False),
                       dlc=d.get("dlc"), data=base64.b64decode(d["data"]), channel=d.get("channel") or None,
                       check=False)


class McapCanWriter(MessageWriter):
    """python-can writer: every received frame to the /can topic of an MCAP file."""

    def __init__(self, file, **kwargs: Any) -> None:
        from mcap.writer import CompressionType, Writer
        self._own = not hasattr(file, "write")
        self.file = open(file, "wb") if self._own else file
        self._w = Writer(self.file, chunk_size=32 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="joint-collision-sim host_tools.mcap_io")
        sid = self._w.register_schema(name="can.Frame", encoding="jsonschema",
                                      data=json.dumps(CAN_SCHEMA, sort_keys=True).encode())
        self._ch = self._w.register_channel(topic=CAN_TOPIC, message_encoding="json", schema_id=sid)
        self._seq = 0
        self._stopped = False
        # python-can's logger stops the bus before the writer, in a finally: a bus whose shutdown raises (a
        # remote bus at Ctrl-C) would leave the file without its last chunk and footer; at exit it is finished
        atexit.register(self.stop)

    def on_message_received(self, msg: can.Message) -> None:
        t = int(round(msg.timestamp * 1e9))
        self._w.add_message(self._ch, log_time=t, publish_time=t, data=frame_json_bytes(msg), sequence=self._seq)
        self._seq += 1

    def file_size(self) -> int:
        return self.file.tell()

    def stop(self) -> None:
        if not self._stopped:
            self._stopped = True
            atexit.unregister(self.stop)
            self._w.finish()
            if self._own:
                self.file.close()


class McapCanReader(MessageReader):
    """python-can reader: the frames of the /can topic, in file order."""

    def __init__(self, file, **kwargs: Any) -> None:
        self.path = Path(file) if not hasattr(file, "read") else Path(getattr(file, "name", "<stream>"))
        self.file = open(file, "rb") if not hasattr(file, "read") else file
        head = self.file.read(8)
        self.file.seek(0)
        if head != b"\x89MCAP0\r\n":
            raise McapLogError(f"{self.path}: not an MCAP file (bad magic at byte 0)")

    def __iter__(self) -> Iterator[can.Message]:
        from mcap.exceptions import McapError
        from mcap.reader import NonSeekingReader
        reader = NonSeekingReader(self.file)
        try:
            for _schema, channel, message in reader.iter_messages(topics=[CAN_TOPIC], log_time_order=False):
                yield json_frame(message.data)
        except (McapError, EOFError) as e:
            raise McapLogError(f"{self.path}: data ends at byte {self.file.tell()} "
                               f"({type(e).__name__}: {e or 'truncated record'})") from None
        except (ValueError, KeyError) as e:
            raise McapLogError(f"{self.path}: a /can record near byte {self.file.tell()} does not decode: {e}") from None

    def stop(self) -> None:
        self.file.close()


def read_metadata(path: str | Path, name: str) -> dict[str, str] | None:
    """A metadata record by name from the start of an MCAP file (written before any chunk)."""
    from mcap.exceptions import McapError
    from mcap.records import Chunk, Metadata
    from mcap.stream_reader import StreamReader
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f).records:
                if isinstance(record, Metadata) and record.name == name:
                    return dict(record.metadata)
                if isinstance(record, Chunk):
                    return None  # our writers put metadata before the first chunk
    except (McapError, EOFError, OSError):
        return None
    return None
