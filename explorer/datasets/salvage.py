"""Reading a damaged or truncated bag up to the damage.

`rosbags` opens a bag by its index: the summary at the end of an MCAP file, the index records at
the end of a ROS 1 bag, a count over the whole `messages` table of a rosbag2 sqlite3 file. A
truncated file, or one overwritten where the index or the table lives, then cannot be opened at
all. These readers walk the file from its start instead, in the order it was written (time order
for a recorder), and stop at the first record that does not read: a length past the end, a chunk
that does not decompress or fails its CRC, an unknown record, a page sqlite calls malformed.
What came before is yielded; `damage` says where it stopped.

`SalvageReader` has the part of `rosbags.highlevel.AnyReader`'s interface `RosbagDataset` uses:
`connections` (each with `.topic`, `.msgtype`), `messages(connections=...)` yielding
(connection, log time ns, raw bytes) and `deserialize(raw, msgtype)`.
"""

from __future__ import annotations

import bz2
import mmap
import sqlite3
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"


class SalvageError(ValueError):
    """Not even the start of the file reads (no magic, no topics table)."""


@dataclass(frozen=True)
class SalvagedConnection:
    id: int
    topic: str
    msgtype: str
    msgdef: str = ""


class SalvageReader:
    """A bag read front to back up to its first damaged record (see the module docstring)."""

    def __init__(self, files: list[Path], storage: str):
        self.files = files
        self.storage = storage  # "mcap", "sqlite3", "ros1"
        self.damage: str | None = None
        self.connections: list[SalvagedConnection] = []
        if storage == "ros1":
            self.typestore = get_typestore(Stores.ROS1_NOETIC)
        else:
            self.typestore = get_typestore(Stores.ROS2_HUMBLE)
        # The connections are the ones met before the damage: one pass to find them.
        for _ in self._records():
            pass
        self._register_types()

    def close(self) -> None:
        pass

    def _register_types(self) -> None:
        known = set(self.typestore.fielddefs)
        for conn in self.connections:
            if conn.msgtype not in known and conn.msgdef:
                try:
                    self.typestore.register(get_types_from_msg(conn.msgdef, conn.msgtype))
                    known.add(conn.msgtype)
                except Exception:  # noqa: BLE001 - a definition that does not parse: its messages do not decode
                    pass

    def deserialize(self, raw: bytes, msgtype: str):
        if self.storage == "ros1":
            return self.typestore.deserialize_ros1(raw, msgtype)
        return self.typestore.deserialize_cdr(raw, msgtype)

    def messages(self, connections=None) -> Iterator[tuple[SalvagedConnection, int, bytes]]:
        wanted = None if connections is None else {c.topic for c in connections}
        by_id = {}
        for kind, item in self._records():
            if kind == "connection":
                by_id[item.id] = item
            elif item[0] in by_id and (wanted is None or by_id[item[0]].topic in wanted):
                yield by_id[item[0]], item[1], item[2]

    def _add(self, conn: SalvagedConnection) -> SalvagedConnection:
        if all(c.id != conn.id for c in self.connections):
            self.connections.append(conn)
        return conn

    def _records(self):
        """('connection', SalvagedConnection) and ('message', (connection id, ns, raw)) in file
        order; sets `damage` where it stops early."""
        self.damage = None
        reader = {"mcap": _mcap_records, "sqlite3": _sqlite_records, "ros1": _ros1_records}[self.storage]
        offset = 0  # connection ids of several files of one rosbag2 must not collide
        for path in self.files:
            try:
                for kind, item in reader(path):
                    if kind == "connection":
                        yield (
                            kind,
                            self._add(SalvagedConnection(item.id + offset, item.topic, item.msgtype, item.msgdef)),
                        )
                    else:
                        yield kind, (item[0] + offset, item[1], item[2])
            except _Stop as stop:
                self.damage = f"{path.name}: {stop}"
                return
            offset += 1 << 20


class _Stop(Exception):  # noqa: N818 - internal: where a walk ended early, and why
    pass


def _take(buf: bytes | memoryview, pos: int, size: int, what: str) -> tuple[bytes, int]:
    if size < 0 or pos + size > len(buf):
        raise _Stop(f"{what} at byte {pos} runs past the end ({size} bytes wanted, {len(buf) - pos} left)")
    return bytes(buf[pos : pos + size]), pos + size


def _string(buf: bytes, pos: int, what: str) -> tuple[str, int]:
    raw, pos = _take(buf, pos, 4, what)
    (n,) = struct.unpack("<I", raw)
    text, pos = _take(buf, pos, n, what)
    try:
        return text.decode(), pos
    except UnicodeDecodeError:
        raise _Stop(f"{what} at byte {pos - n} is not text") from None


# ---- MCAP -----------------------------------------------------------------------------------
def _mcap_decompress(data: bytes, compression: str, size: int, crc: int, where: int) -> bytes:
    from rosbags.rosbag2.storage_mcap import decompress  # zstd / lz4 / none, size and CRC checked

    try:
        return decompress(data, compression, size, crc)
    except Exception as exc:  # noqa: BLE001 - zstd/lz4 raise their own types on corrupt data
        raise _Stop(f"chunk at byte {where} does not decompress ({type(exc).__name__}: {exc})") from None


def _mcap_walk(buf: bytes, pos: int, end: int, schemas: dict, nested: bool, base: int):
    while pos < end:
        where = base + pos
        head, pos = _take(buf, pos, 9, "record header")
        op, size = head[0], struct.unpack("<Q", head[1:])[0]
        body, pos = _take(buf, pos, size, f"record 0x{op:02x}")
        if op == 0x03:  # schema
            (sid,) = struct.unpack_from("<H", body)
            name, p = _string(body, 2, "schema name")
            _, p = _string(body, p, "schema encoding")
            data, _ = _string(body, p, "schema data")
            schemas[sid] = (name, data)
        elif op == 0x04:  # channel
            cid, sid = struct.unpack_from("<HH", body)
            topic, _ = _string(body, 4, "channel topic")
            name, data = schemas.get(sid, ("", ""))
            yield "connection", SalvagedConnection(cid, topic, name, data)
        elif op == 0x05:  # message
            if size < 22:
                raise _Stop(f"message record at byte {where} is {size} bytes")
            cid, _, log_time, _ = struct.unpack_from("<HIQQ", body)
            yield "message", (cid, log_time, body[22:])
        elif op == 0x06 and not nested:  # chunk
            if size < 40:
                raise _Stop(f"chunk at byte {where} is {size} bytes")
            _, _, usize, crc = struct.unpack_from("<QQQI", body)
            compression, p = _string(body, 28, "chunk compression")
            raw, p = _take(body, p, 8, "chunk size")
            data, _ = _take(body, p, struct.unpack("<Q", raw)[0], "chunk data")
            inner = _mcap_decompress(data, compression, usize, crc, where)
            yield from _mcap_walk(inner, 0, len(inner), schemas, True, where)
        elif op in (0x02, 0x0F):  # footer, data end: the messages are over
            return
        elif op == 0x00 or op > 0x10:
            raise _Stop(f"unknown record 0x{op:02x} at byte {where}")


def _mapped(path: Path, magic: bytes, what: str):
    """The file memory-mapped (a bag of many GB is not read into memory), checked for `magic`."""
    with open(path, "rb") as f:
        if path.stat().st_size < len(magic):
            raise SalvageError(f"{path.name} is not {what} (shorter than its magic)")
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    if buf[: len(magic)] != magic:
        buf.close()
        raise SalvageError(f"{path.name} is not {what} (no magic)")
    return buf


def _mcap_records(path: Path):
    buf = _mapped(path, MCAP_MAGIC, "an MCAP file")
    try:
        yield from _mcap_walk(buf, len(MCAP_MAGIC), len(buf), {}, False, 0)
    except (struct.error, UnicodeDecodeError) as exc:
        raise _Stop(f"a record does not parse ({type(exc).__name__}: {exc})") from None
    finally:
        buf.close()


# ---- rosbag2 sqlite3 ------------------------------------------------------------------------
def _sqlite_records(path: Path):
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro&immutable=1", uri=True)
    except sqlite3.Error as exc:
        raise SalvageError(f"{path.name} does not open as sqlite: {exc}") from None
    try:
        # A truncated file holds fewer pages than its header says; sqlite refuses it as corrupt
        # unless the schema is "writable", when it reads the pages the file has.
        db.execute("PRAGMA writable_schema=ON")
        try:
            topics = db.execute("SELECT id, name, type FROM topics ORDER BY id").fetchall()
        except sqlite3.Error as exc:
            raise SalvageError(f"{path.name}: its topics table does not read ({exc})") from None
        defs = {}
        try:
            defs = dict(db.execute("SELECT topic_type, encoded_message_definition FROM message_definitions"))
        except sqlite3.Error:
            pass  # older schema versions have no definitions: the default typestore decodes
        for tid, name, msgtype in topics:
            yield "connection", SalvagedConnection(tid, name, msgtype, defs.get(msgtype, ""))
        last = 0
        try:
            for tid, stamp, data in db.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"):
                last += 1
                yield "message", (tid, int(stamp), bytes(data))
        except sqlite3.Error as exc:
            raise _Stop(f"the messages table stops reading after {last} rows ({exc})") from None
    finally:
        db.close()


# ---- ROS 1 ----------------------------------------------------------------------------------
def _ros1_header(raw: bytes) -> dict[str, bytes]:
    fields, pos = {}, 0
    while pos < len(raw):
        head, pos = _take(raw, pos, 4, "header field")
        field, pos = _take(raw, pos, struct.unpack("<I", head)[0], "header field")
        name, sep, value = field.partition(b"=")
        if not sep:
            raise _Stop("a record header field without '='")
        fields[name.decode(errors="replace")] = value
    return fields


def _ros1_walk(buf: bytes, pos: int, nested: bool, base: int):
    while pos < len(buf):
        where = base + pos
        head, pos = _take(buf, pos, 4, "record header length")
        header = _ros1_header(_take(buf, pos, struct.unpack("<I", head)[0], "record header")[0])
        pos += struct.unpack("<I", head)[0]
        size_raw, pos = _take(buf, pos, 4, "record data length")
        data, pos = _take(buf, pos, struct.unpack("<I", size_raw)[0], "record data")
        op = header.get("op", b"\xff")[:1]
        if op == b"\x07":  # connection
            conn = _ros1_header(data)
            yield (
                "connection",
                SalvagedConnection(
                    struct.unpack("<I", header["conn"])[0],
                    header["topic"].decode(),
                    _ros2_name(conn.get("type", b"").decode()),
                    conn.get("message_definition", b"").decode(errors="replace"),
                ),
            )
        elif op == b"\x02":  # message data
            sec, nsec = struct.unpack("<II", header["time"])
            yield "message", (struct.unpack("<I", header["conn"])[0], sec * 1_000_000_000 + nsec, data)
        elif op == b"\x05" and not nested:  # chunk
            compression = header.get("compression", b"none").decode()
            try:
                if compression == "none":
                    inner = data
                elif compression == "bz2":
                    inner = bz2.decompress(data)
                elif compression == "lz4":
                    import lz4.frame

                    inner = lz4.frame.decompress(data)
                else:
                    raise _Stop(f"chunk at byte {where}: unknown compression {compression!r}")
            except _Stop:
                raise
            except Exception as exc:  # noqa: BLE001 - bz2/lz4 raise their own types on corrupt data
                raise _Stop(f"chunk at byte {where} does not decompress ({type(exc).__name__}: {exc})") from None
            yield from _ros1_walk(inner, 0, True, where)
        elif op not in (b"\x03", b"\x04", b"\x06"):  # bag header, index data, chunk info: skipped
            raise _Stop(f"unknown record op {op!r} at byte {where}")


def _ros2_name(ros1_type: str) -> str:
    """`sensor_msgs/Image` -> `sensor_msgs/msg/Image` (rosbags' names for ROS 1 types too)."""
    pkg, _, name = ros1_type.partition("/")
    return f"{pkg}/msg/{name}" if name and "/msg/" not in ros1_type else ros1_type


def _ros1_records(path: Path):
    buf = _mapped(path, ROS1_MAGIC, "a ROS 1 bag ('#ROSBAG V2.0')")
    try:
        yield from _ros1_walk(buf, len(ROS1_MAGIC), False, 0)
    except (KeyError, struct.error, UnicodeDecodeError) as exc:
        raise _Stop(f"a record does not parse ({type(exc).__name__}: {exc})") from None
    finally:
        buf.close()


def salvage_reader(path: Path) -> SalvageReader:
    """The salvage reader of the bag at `path` (a rosbag2 folder or a ROS 1 .bag file)."""
    path = Path(path)
    if path.is_file():
        return SalvageReader([path], "ros1")
    mcap, db3 = sorted(path.glob("*.mcap")), sorted(path.glob("*.db3"))
    if mcap:
        return SalvageReader(mcap, "mcap")
    if db3:
        return SalvageReader(db3, "sqlite3")
    raise SalvageError(f"{path} holds no .mcap or .db3 file")
