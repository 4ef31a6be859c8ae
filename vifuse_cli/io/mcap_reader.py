"""Streaming reader for ROS 2 MCAP recordings, robust to the ways real recordings break.

:class:`McapFile` opens a file, reads its summary with ``mcap.reader.make_reader`` when there is one
(channels, schemas, per-channel message counts, chunk indexes), and then streams the data section
once, in file order, chunk by chunk: for every chunk it yields, per wanted channel, the log times and
raw CDR payloads (:class:`Batch`), which the caller decodes in bulk (:mod:`vifuse_cli.io.cdr`).
Memory is bounded by one chunk. Chunks without a wanted channel are skipped undecompressed when the
summary's chunk index says so. Given a ``hasher``, a worker thread hashes every byte of the file (for
the manifest's sha256) from a memory map of the same page-cache pages the scan reads, a little ahead of
the scan, so the file is read from disk once and the hash overlaps the decoding.

The record loop is our own (a few ``struct.unpack_from`` per message, cheaper than building
``mcap.records.Message`` objects) because it must also:

- read a **truncated** file (recorder crash: no footer or summary) up to its last complete record,
  reporting the offset and the number of bytes left unread (:attr:`ScanReport.truncated_at`);
- locate a **corrupt chunk** (bad compression, CRC mismatch, broken inner record) by byte offset: with
  ``on_corrupt="error"`` a :class:`~vifuse_cli.errors.RecordingError` names the file and offset; with
  ``"skip"`` the chunk is left out and its messages are counted per topic from the message indexes that
  follow it.
"""

from __future__ import annotations

import io
import os
import struct
import sys
import threading
import zlib
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vifuse_cli.errors import RecordingError

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
OP_DATA_END = 0x0F
_MAX_OPCODE = 0x0F

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")

UNCHUNKED_BATCH = 2048  # messages per batch for files without chunks


@dataclass(frozen=True)
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes = field(repr=False)

    @property
    def schema_text(self) -> str:
        return self.schema_data.decode("utf-8", errors="replace")


class Batch:
    """Messages of one channel from one chunk, in file order.

    Chunk-backed batches keep the decompressed chunk (``buffer``) and the payload byte ranges
    ``buffer[starts[i]:ends[i]]``, so bulk decoders can gather straight from the chunk with numpy
    (:func:`vifuse_cli.io.cdr.compressed_image_batch`); ``payloads`` (zero-copy memoryviews) is built on
    first use. The buffer's bytes never change while anything refers to it (the reader reuses a chunk
    buffer only once nothing else holds it), so callers may keep references to it instead of copies.
    """

    __slots__ = ("channel", "log_t_ns", "buffer", "starts", "ends", "_payloads")

    def __init__(
        self,
        channel: ChannelInfo,
        log_t_ns: np.ndarray,
        payloads: list[bytes] | None = None,
        buffer: bytes | None = None,
        starts: np.ndarray | None = None,
        ends: np.ndarray | None = None,
    ):
        self.channel = channel
        self.log_t_ns = log_t_ns  # int64
        self._payloads = payloads
        self.buffer, self.starts, self.ends = buffer, starts, ends

    @property
    def payloads(self) -> list[bytes]:
        if self._payloads is None:
            view = memoryview(self.buffer)  # type: ignore[arg-type]
            self._payloads = [view[s:e] for s, e in zip(self.starts.tolist(), self.ends.tolist(), strict=True)]  # type: ignore[union-attr]
        return self._payloads

    def __len__(self) -> int:
        return len(self.log_t_ns)


@dataclass
class CorruptChunk:
    offset: int
    reason: str
    lost: dict[str, int] = field(default_factory=dict)  # topic -> messages left out (from message indexes)


@dataclass
class ScanReport:
    """What the scan saw beyond the messages it delivered."""

    has_summary: bool = False
    truncated_at: int | None = None  # byte offset of the first incomplete record
    truncated_bytes: int = 0
    corrupt_chunks: list[CorruptChunk] = field(default_factory=list)
    delivered: dict[str, int] = field(default_factory=lambda: defaultdict(int))  # wanted topic -> messages
    other_topics: dict[str, int] = field(default_factory=lambda: defaultdict(int))  # topic -> messages
    topics: dict[str, ChannelInfo] = field(default_factory=dict)  # every topic seen
    summary_counts: dict[str, int] | None = None  # from the summary statistics


def _read_string(buf: memoryview | bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise ValueError("string runs past the record")
    return bytes(buf[pos + 4 : end]).decode("utf-8"), end


def _parse_schema(body: memoryview | bytes) -> tuple[int, str, str, bytes]:
    (sid,) = _U16.unpack_from(body, 0)
    name, pos = _read_string(body, 2)
    enc, pos = _read_string(body, pos)
    (n,) = _U32.unpack_from(body, pos)
    if pos + 4 + n > len(body):
        raise ValueError("schema data runs past the record")
    return sid, name, enc, bytes(body[pos + 4 : pos + 4 + n])


def _parse_channel(body: memoryview | bytes) -> tuple[int, int, str, str]:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, pos = _read_string(body, 4)
    enc, pos = _read_string(body, pos)
    return cid, sid, topic, enc


def _libdeflate_crc32() -> Any:
    """``libdeflate_crc32`` from the system libdeflate (carry-less multiply: ~4x zlib's crc32), or None.

    Only an accelerator: the value is the same CRC-32 as :func:`zlib.crc32` (tested); without the
    library, zlib's is used.
    """
    import ctypes
    import ctypes.util

    # PyDLL: the call keeps the GIL (a 1 MB chunk takes ~40 us; releasing and re-taking the GIL
    # around it costs more than that on a busy machine). The usual soname first: find_library runs
    # `ldconfig -p` in a subprocess, paid by every process that imports this module.
    fn = None
    for name in ("libdeflate.so.0", None):
        name = name or ctypes.util.find_library("deflate")
        if not name:
            return None
        try:
            fn = ctypes.PyDLL(name).libdeflate_crc32
            break
        except (OSError, AttributeError):
            continue
    if fn is None:
        return None
    fn.restype = ctypes.c_uint32
    fn.argtypes = [ctypes.c_uint32, ctypes.c_void_p, ctypes.c_size_t]
    if fn(0, b"123456789", 9) != zlib.crc32(b"123456789"):  # the CRC-32 check value, 0xCBF43926
        return None

    def crc32(data: bytes | bytearray | memoryview) -> int:
        if isinstance(data, bytes):
            return int(fn(0, data, len(data)))
        view = memoryview(data)
        if view.readonly or not view.c_contiguous:
            return zlib.crc32(view)
        n = view.nbytes
        return int(fn(0, (ctypes.c_char * n).from_buffer(view) if n else None, n))

    return crc32


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32 (the MCAP chunk checksum) of ``data`` (bytes or a buffer)."""
    return _CRC32(data)


_CRC32 = _libdeflate_crc32() or zlib.crc32


_ZSTD = threading.local()  # one zstd decompression context per thread, reused chunk after chunk
POOLED_MAX = 64 << 20  # chunks up to this size decompress into reused buffers; bigger ones get their own


def _zstd() -> Any:
    dctx = getattr(_ZSTD, "dctx", None)
    if dctx is None:
        import zstandard

        dctx = _ZSTD.dctx = zstandard.ZstdDecompressor()
    return dctx


def _decompress(compression: str, data: bytes | memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        return _zstd().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise ValueError(f"unsupported chunk compression {compression!r} (expected zstd, lz4 or none)")


def _decompress_into(compression: str, data: memoryview, out: memoryview) -> int | None:
    """Decompress ``data`` into ``out`` (exactly ``len(out)`` bytes expected); the number of bytes the
    data holds when that differs (``len(out) + 1`` for "more"), None when written in full, or
    ``NotImplemented`` for a compression without an in-place decoder."""
    if compression == "":
        if len(data) != len(out):
            return len(data)
        out[:] = data
        return None
    if compression == "zstd":
        reader = _zstd().stream_reader(data, read_across_frames=False)
        got = reader.readinto(out)
        while got < len(out):  # readinto may stop early at a block boundary
            more = reader.readinto(out[got:])
            if more == 0:
                return got
            got += more
        return len(out) + 1 if reader.read(1) else None
    return NotImplemented  # type: ignore[return-value]


class _ChunkBuffers:
    """Reused buffers for decompressed chunks.

    A chunk's buffer backs the :class:`Batch` objects made from it and whatever the caller keeps of
    them (image bytes waiting in a reorder buffer or a writer queue as Arrow buffers or memoryviews):
    each of these holds a reference to the buffer's array. A buffer is handed out again only once
    nothing but this pool refers to it (its CPython reference count), so reuse never changes bytes that
    anyone can still see. Reusing buffers instead of allocating a fresh one per chunk saves the page
    faults of new memory (as much CPU as the decompression itself when the chunks are mostly images);
    new buffers are left uninitialized (``np.empty``): the decompression writes every byte handed out.
    """

    def __init__(self) -> None:
        self._bufs: list[np.ndarray] = []

    def get(self, size: int) -> memoryview:
        """A writable view of ``size`` bytes that nobody else refers to."""
        bufs = self._bufs
        for i in range(len(bufs)):
            if sys.getrefcount(bufs[i]) == 2:  # the list and getrefcount's argument: free
                if len(bufs[i]) < size:
                    bufs[i] = np.empty(size + size // 8, np.uint8)
                return memoryview(bufs[i])[:size]
        buf = np.empty(max(size + size // 8, 1 << 20), np.uint8)
        bufs.append(buf)
        return memoryview(buf)[:size]


class McapFile:
    """One MCAP file, read once in a streaming pass.

    Parameters
    ----------
    path
        The ``.mcap`` file.
    on_corrupt
        ``"error"`` (default): a corrupt chunk raises RecordingError naming the byte offset;
        ``"skip"``: it is left out and counted in :attr:`report`.
    """

    def __init__(self, path: Path | str, on_corrupt: str = "error"):
        self.path = Path(path)
        if on_corrupt not in ("error", "skip"):
            raise ValueError(f"on_corrupt must be 'error' or 'skip', got {on_corrupt!r}")
        self.on_corrupt = on_corrupt
        self.size = self.path.stat().st_size
        self.report = ScanReport()
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._channels: dict[int, ChannelInfo] = {}
        self._chunk_channels: dict[int, set[int]] = {}  # chunk offset -> channel ids (summary)
        self._chunk_offsets: list[int] = []
        self._buffers = _ChunkBuffers()
        self.hashed_bytes = 0  # bytes given to the hasher by the last iter_batches (the file size)
        self.hash_ok = False  # whether that hash covers the whole file in order
        self._hashing: _FileHasher | None = None
        with self.path.open("rb") as fh:
            head = fh.read(8)
            if head != MAGIC:
                raise RecordingError(f"{self.path}: not an MCAP file (bad magic bytes at offset 0)")
            fh.seek(max(self.size - 8, 0))
            tail_ok = self.size >= 16 and fh.read(8) == MAGIC
        self._complete = tail_ok  # ends with the magic: not cut off (it may still lack a summary)
        if tail_ok:
            self._read_summary()

    # ------------------------------------------------------------------ summary

    def _read_summary(self) -> None:
        from mcap.reader import make_reader

        try:
            with self.path.open("rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception:  # a damaged summary is the same as none: the data section is scanned
            return
        if summary is None:
            return
        self.report.has_summary = True
        for sid, s in summary.schemas.items():
            self._schemas[sid] = (s.name, s.encoding, s.data)
        for cid, c in summary.channels.items():
            self._channels[cid] = self._channel_info(cid, c.schema_id, c.topic, c.message_encoding)
            self.report.topics.setdefault(c.topic, self._channels[cid])
        if summary.statistics is not None and summary.statistics.channel_message_counts:
            counts: dict[str, int] = defaultdict(int)
            for cid, n in summary.statistics.channel_message_counts.items():
                if cid in self._channels:
                    counts[self._channels[cid].topic] += int(n)
            for c in self._channels.values():
                counts.setdefault(c.topic, 0)
            self.report.summary_counts = dict(counts)
        for ci in summary.chunk_indexes:
            if ci.message_index_offsets:
                self._chunk_channels[ci.chunk_start_offset] = set(ci.message_index_offsets)
            self._chunk_offsets.append(ci.chunk_start_offset)
        self._chunk_offsets.sort()

    def _channel_info(self, cid: int, sid: int, topic: str, msg_enc: str) -> ChannelInfo:
        name, enc, data = self._schemas.get(sid, ("", "", b""))
        return ChannelInfo(cid, topic, msg_enc, name, enc, data)

    def summary_topics(self) -> dict[str, ChannelInfo] | None:
        """Topics from the summary (None when the file has no usable summary)."""
        return dict(self.report.topics) if self.report.has_summary else None

    def describe_topics(self) -> str:
        return describe_topics(self.report.topics)

    # ------------------------------------------------------------------ scan

    def iter_batches(self, topics: Iterable[str], hasher: Any = None, wait_for_hash: bool = True) -> Iterator[Batch]:
        """Stream every message of ``topics`` once, in file order, as per-chunk batches.

        With ``hasher`` (a ``hashlib`` object) every byte of the file, in order, also goes to
        ``hasher.update``, from a worker thread that maps the file while the scan reads it
        (:class:`_FileHasher`: no second copy of the bytes, and the scan never waits for the hash).
        After the iteration :attr:`hashed_bytes` is the number of bytes hashed and :attr:`hash_ok`
        whether that is the whole file; with ``wait_for_hash=False`` the hash may still be running
        when the iteration ends (so the caller can go on with other work), and :meth:`wait_for_hash`
        waits for it and sets these two.
        """
        wanted_topics = set(topics)
        report = self.report
        count_others = report.summary_counts is None
        hashing = _FileHasher(self.path, self.size, hasher) if hasher is not None else None
        self.hashed_bytes, self.hash_ok = 0, False
        try:
            with self.path.open("rb", buffering=0) as raw:
                src = _Source(raw, hashing.progress if hashing is not None else None)
                yield from self._scan_file(src, wanted_topics, count_others)
        except BaseException:
            if hashing is not None:
                hashing.cancel()
            raise
        if hashing is not None:
            hashing.release()
            self._hashing = hashing
            if wait_for_hash:
                self.wait_for_hash()
        if report.summary_counts is not None:
            for topic, n in report.summary_counts.items():
                if topic not in wanted_topics and n:
                    report.other_topics[topic] = n
            if report.corrupt_chunks:  # what the message indexes did not account for
                last = report.corrupt_chunks[-1]
                for topic in wanted_topics:
                    counted = sum(c.lost.get(topic, 0) for c in report.corrupt_chunks)
                    missing = report.summary_counts.get(topic, 0) - report.delivered.get(topic, 0) - counted
                    if missing > 0:
                        last.lost[topic] = last.lost.get(topic, 0) + missing

    def wait_for_hash(self) -> bool:
        """Wait for the hash of the last :meth:`iter_batches` to finish; returns :attr:`hash_ok`."""
        hashing, self._hashing = self._hashing, None
        if hashing is not None:
            self.hash_ok = hashing.finish()
            self.hashed_bytes = hashing.hashed
        return self.hash_ok

    def cancel_hash(self) -> None:
        """Stop the hash of the last :meth:`iter_batches` (the caller no longer needs it)."""
        hashing, self._hashing = self._hashing, None
        if hashing is not None:
            hashing.cancel()

    def _scan_file(self, src: _Source, wanted_topics: set[str], count_others: bool) -> Iterator[Batch]:
        report = self.report
        src.read(8)  # magic, checked in __init__
        pos = 8
        pending_corrupt: CorruptChunk | None = None
        loose: dict[int, tuple[list[int], list[bytes]]] = {}
        loose_n = 0
        while True:
            head = src.read(9)
            if len(head) < 9:
                self._truncated(pos)
                break
            op, length = _REC.unpack(head)
            body_start = pos + 9
            bad_opcode = op == 0 or _MAX_OPCODE < op < 0x80
            if bad_opcode or length > self.size - body_start:
                if not self._complete:  # recorder crash: the last record was cut off
                    self._truncated(pos)
                    break
                what = (
                    f"invalid record header (opcode {op})"
                    if bad_opcode
                    else (f"record length {length} runs past the end of the file")
                )
                cc = self._corrupt(pos, what)  # raises unless on_corrupt == "skip"
                nxt = self._next_chunk_offset(pos)
                if nxt is None:
                    cc.lost["<rest of file>"] = self.size - pos
                    break
                src.skip_to(nxt)
                pos = nxt
                continue
            if op == OP_MESSAGE_INDEX and pending_corrupt is not None:
                body = src.read(length)
                (cid,) = _U16.unpack_from(body, 0)
                (n,) = _U32.unpack_from(body, 2)
                ch = self._channels.get(cid)
                topic = ch.topic if ch else f"<channel {cid}>"
                pending_corrupt.lost[topic] = pending_corrupt.lost.get(topic, 0) + n // 16
                pos = body_start + length
                continue
            pending_corrupt = None
            if op == OP_CHUNK:
                want = self._chunk_wanted(pos, wanted_topics)
                if want is False:
                    src.skip(length)
                else:
                    body = src.read_large(length)
                    if len(body) != length:
                        self._truncated(pos)
                        break
                    try:
                        records = self._chunk_records(body)
                    except ValueError as exc:
                        pending_corrupt = self._corrupt(pos, str(exc))
                    else:
                        try:
                            yield from self._scan_records(records, wanted_topics, count_others, pos)
                        except _CorruptInner as exc:
                            pending_corrupt = self._corrupt(pos, str(exc))
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                body = src.read(length)
                if op == OP_MESSAGE:
                    cid, _seq, log_t, _pub = _MSG.unpack_from(body, 0)
                    ch = self._channels.get(cid)
                    if ch is None:
                        raise RecordingError(
                            f"{self.path}: message at byte offset {pos} uses channel "
                            f"{cid}, which no Channel record defines"
                        )
                    if ch.topic in wanted_topics:
                        bucket = loose.setdefault(cid, ([], []))
                        bucket[0].append(log_t)
                        bucket[1].append(body[22:])
                        loose_n += 1
                        if loose_n >= UNCHUNKED_BATCH:
                            yield from self._flush(loose)
                            loose_n = 0
                    elif count_others:
                        report.other_topics[ch.topic] += 1
                else:
                    self._definition(op, body, pos)
            elif op in (OP_DATA_END, OP_FOOTER):
                break
            else:
                src.skip(length)
            pos = body_start + length
        yield from self._flush(loose)

    def _flush(self, loose: dict[int, tuple[list[int], list[bytes]]]) -> Iterator[Batch]:
        for cid, (times, payloads) in loose.items():
            if payloads:
                ch = self._channels[cid]
                self.report.delivered[ch.topic] += len(payloads)
                yield Batch(ch, np.asarray(times, dtype=np.int64), list(payloads))
        loose.clear()

    def _chunk_wanted(self, offset: int, wanted_topics: set[str]) -> bool | None:
        """False if the summary says the chunk at ``offset`` holds none of the wanted topics."""
        if not self.report.has_summary or self.report.summary_counts is None:
            return None
        ids = self._chunk_channels.get(offset)
        if ids is None:
            return None
        return any(self._channels[c].topic in wanted_topics for c in ids if c in self._channels)

    def _chunk_records(self, body: bytes | memoryview) -> bytes | memoryview:
        try:
            _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
            compression, pos = _read_string(body, 28)
            (n,) = _U64.unpack_from(body, pos)
        except (struct.error, UnicodeDecodeError) as exc:
            raise ValueError(f"unreadable chunk header ({exc})") from exc
        if pos + 8 + n > len(body):
            raise ValueError("chunk data runs past the record")
        compressed = memoryview(body)[pos + 8 : pos + 8 + n]
        data: bytes | memoryview
        try:
            got: Any = NotImplemented
            if usize <= POOLED_MAX and compression in ("", "zstd"):
                data = self._buffers.get(usize)
                got = _decompress_into(compression, compressed, data)
            if got is NotImplemented:
                data = _decompress(compression, compressed, usize)
                got = None if len(data) == usize else len(data)
        except ValueError:
            raise
        except Exception as exc:  # zstd/lz4 raise their own error types
            raise ValueError(f"{compression} decompression failed ({exc})") from exc
        if got is not None:
            what = f"more than {usize} bytes" if got > usize else f"{got} bytes"
            raise ValueError(f"chunk decompressed to {what}, header says {usize}")
        if crc != 0 and crc32(data) != crc:
            raise ValueError("chunk CRC mismatch")
        return data

    def _scan_records(
        self, data: bytes | memoryview, wanted_topics: set[str], count_others: bool, chunk_offset: int
    ) -> Iterator[Batch]:
        """Messages inside one decompressed chunk. Validates the whole chunk before yielding anything."""
        rec_unpack, msg_unpack = _REC.unpack_from, _MSG.unpack_from
        channels = self._channels
        buckets: dict[int, tuple[list[int], list[int], list[int]]] = {}  # log times, payload starts, ends
        others = self.report.other_topics
        wanted_ids = {cid for cid, c in channels.items() if c.topic in wanted_topics}
        pos, n = 0, len(data)
        while pos < n:
            if pos + 9 > n:
                raise _CorruptInner("record header runs past the chunk end")
            op, length = rec_unpack(data, pos)
            body = pos + 9
            end = body + length
            if end > n:
                raise _CorruptInner(f"inner record (opcode {op}) runs past the chunk end")
            if op == OP_MESSAGE:
                if length < 22:
                    raise _CorruptInner("message record shorter than its fixed fields")
                cid, _seq, log_t, _pub = msg_unpack(data, body)
                if cid in wanted_ids:
                    b = buckets.get(cid)
                    if b is None:
                        b = buckets[cid] = ([], [], [])
                    b[0].append(log_t)
                    b[1].append(body + 22)
                    b[2].append(end)
                elif cid not in channels:
                    raise _CorruptInner(f"message uses channel {cid}, which no Channel record defines")
                elif count_others:
                    others[channels[cid].topic] += 1
            elif op in (OP_SCHEMA, OP_CHANNEL):
                try:
                    self._definition(op, data[body:end], chunk_offset)
                except ValueError as exc:
                    raise _CorruptInner(str(exc)) from exc
                wanted_ids = {cid for cid, c in channels.items() if c.topic in wanted_topics}
            elif op == 0 or _MAX_OPCODE < op < 0x80:
                raise _CorruptInner(f"invalid inner record opcode {op}")
            pos = end
        batches = []
        for cid, (times, starts, ends) in buckets.items():
            try:
                log_t_ns = np.asarray(times, dtype=np.int64)
            except OverflowError:
                raise _CorruptInner(f"message log time {max(times)} ns is beyond the int64 range") from None
            batches.append((channels[cid], log_t_ns, starts, ends))
        for ch, log_t_ns, starts, ends in batches:
            self.report.delivered[ch.topic] += len(log_t_ns)
            yield Batch(
                ch,
                log_t_ns,
                buffer=data,
                starts=np.asarray(starts, dtype=np.int64),
                ends=np.asarray(ends, dtype=np.int64),
            )

    def _definition(self, op: int, body: bytes, offset: int) -> None:
        try:
            if op == OP_SCHEMA:
                sid, name, enc, data = _parse_schema(body)
                self._schemas[sid] = (name, enc, data)
            else:
                cid, sid, topic, enc = _parse_channel(body)
                if cid not in self._channels or not self._channels[cid].schema_name:
                    if sid != 0 and sid not in self._schemas:
                        raise ValueError(f"channel {topic!r} refers to schema {sid}, which is not defined")
                    self._channels[cid] = self._channel_info(cid, sid, topic, enc)
                    self.report.topics.setdefault(topic, self._channels[cid])
        except (struct.error, UnicodeDecodeError) as exc:
            what = "schema" if op == OP_SCHEMA else "channel"
            raise ValueError(f"unreadable {what} record ({exc})") from exc

    # ------------------------------------------------------------------ faults

    def _truncated(self, pos: int) -> None:
        self.report.truncated_at = pos
        self.report.truncated_bytes = max(self.size - pos, 0)

    def _corrupt(self, offset: int, reason: str) -> CorruptChunk:
        if self.on_corrupt == "error":
            raise RecordingError(
                f"{self.path}: corrupt chunk at byte offset {offset}: {reason} "
                "(use --on-corrupt skip to ingest the rest and count what is lost)"
            )
        cc = CorruptChunk(offset, reason)
        self.report.corrupt_chunks.append(cc)
        return cc

    def _next_chunk_offset(self, pos: int) -> int | None:
        for off in self._chunk_offsets:
            if off > pos:
                return off
        return None


def describe_topics(topics: dict[str, ChannelInfo]) -> str:
    """``/a/imu (sensor_msgs/msg/Imu), /tf (tf2_msgs/msg/TFMessage)`` for error messages."""
    if not topics:
        return "no topics"
    return ", ".join(f"{t} ({c.schema_name or 'no schema'})" for t, c in sorted(topics.items()))


def is_rosbag2_folder(folder: Path) -> bool:
    """A ``ros2 bag record`` output folder: ``metadata.yaml`` and/or ``*.mcap`` split files."""
    folder = Path(folder)
    if not folder.is_dir():
        return False
    meta = folder / "metadata.yaml"
    if meta.is_file():
        with meta.open("rb") as fh:
            if b"rosbag2_bagfile_information" in fh.read(1 << 16):
                return True
    return any(folder.glob("*.mcap"))


def _split_index(path: Path) -> tuple[int, str]:
    """``flight_12.mcap`` -> (12, name): split files in numeric order (``_10`` after ``_9``)."""
    stem = path.name.split(".")[0]
    tail = stem.rsplit("_", 1)[-1]
    return (int(tail) if tail.isdigit() else -1, path.name)


def mcap_files(source: Path) -> list[Path]:
    """The MCAP files of a source: the file itself, or the split files of a rosbag2 folder in recording
    order (``metadata.yaml`` ``relative_file_paths``, else ``*.mcap`` by split index).

    Raises RecordingError naming what is not supported: other rosbag2 storage plugins (sqlite3 ``.db3``)
    and file-level compression (``*.mcap.zstd``).
    """
    source = Path(source)
    if not source.is_dir():
        return [source]
    meta_path = source / "metadata.yaml"
    names: list[str] | None = None
    if meta_path.is_file():
        import yaml

        try:
            doc = yaml.safe_load(meta_path.read_text(encoding="utf-8")) or {}
        except (yaml.YAMLError, OSError, UnicodeDecodeError) as exc:
            raise RecordingError(f"{meta_path}: unreadable rosbag2 metadata ({exc})") from exc
        info = doc.get("rosbag2_bagfile_information", {}) if isinstance(doc, dict) else {}
        storage = str(info.get("storage_identifier", "mcap"))
        if storage != "mcap":
            raise RecordingError(
                f"{meta_path}: rosbag2 storage {storage!r} is not supported, only 'mcap' "
                "(convert with `ros2 bag convert` to the mcap storage, e.g. `-s mcap`)"
            )
        if str(info.get("compression_mode", "") or "").upper() == "FILE":
            raise RecordingError(
                f"{meta_path}: file-compressed rosbag2 ({info.get('compression_format')}, compression_mode FILE) "
                "is not supported: decompress the split files first (e.g. `zstd -d *.mcap.zstd`), "
                "and remove compression_mode from metadata.yaml"
            )
        paths = info.get("relative_file_paths")
        if isinstance(paths, list) and paths:
            names = [str(n) for n in paths]
    if names is None:
        found = sorted(source.glob("*.mcap"), key=_split_index)
        if not found:
            other = sorted(p.name for p in source.iterdir() if p.suffix in (".db3", ".zstd", ".bag"))
            raise RecordingError(
                f"{source}: no .mcap files in the recording folder"
                + (f" (it has {', '.join(other)}: not supported, convert to mcap)" if other else "")
            )
        return found
    files = []
    for n in names:
        p = source / n
        if not p.is_file():
            raise RecordingError(f"{meta_path}: relative_file_paths names {n}, which is not in {source}")
        if p.suffix != ".mcap":
            raise RecordingError(f"{p}: not an .mcap split file (compressed or another storage); not supported")
        files.append(p)
    return files


class _Source:
    """Sequential reads of one file. Large reads (chunk records) land in one of two rotating buffers,
    so a chunk's bytes stay valid while the next record is read."""

    LARGE = 4 << 20

    def __init__(self, raw: Any, progress: Any = None):
        # a small buffer: reads larger than it (chunk records) go straight from the file into the
        # caller's buffer instead of through this one (a copy of most of the file otherwise)
        self.fh = io.BufferedReader(raw, buffer_size=1 << 16)
        self.pos = 0
        self._progress = progress  # called with the position after each large read or skip
        self._bufs = [bytearray(self.LARGE), bytearray(self.LARGE)]
        self._turn = 0

    def read(self, n: int) -> bytes:
        b = self.fh.read(n)
        self.pos += len(b)
        return b

    def read_large(self, n: int) -> memoryview:
        """Up to ``n`` bytes (fewer at the end of the file), valid until the next-but-one call."""
        i = self._turn
        self._turn ^= 1
        if len(self._bufs[i]) < n:  # a new buffer: the old one may still be exported
            self._bufs[i] = bytearray(max(n, 2 * len(self._bufs[i])))
        view = memoryview(self._bufs[i])[:n]
        got = self.fh.readinto(view) or 0
        self.pos += got
        if self._progress is not None:
            self._progress(self.pos)
        return view[:got]

    def skip(self, n: int) -> None:
        self.fh.seek(n, io.SEEK_CUR)
        self.pos += n
        if self._progress is not None:
            self._progress(self.pos)

    def skip_to(self, offset: int) -> None:
        self.fh.seek(offset)
        self.pos = offset


class _FileHasher:
    """``hasher.update`` over every byte of a file, in order, in a worker thread of its own.

    The worker reads the file window by window into one reused buffer (``os.preadv`` and
    ``hasher.update`` both release the GIL), so the hash runs on the other core
    while the scan reads, decompresses and decodes, and the scan never waits for it (only
    :meth:`finish` does). The worker stays at most ``LEAD`` bytes ahead of the scan's read position:
    on a file that is not in the page cache yet, the pages it pulls in are still cached when the scan
    gets there, so the disk is read once. A file that is shorter than ``size`` by the time a window is
    read (cut while being read) stops the hash short: :meth:`finish` then returns False.
    """

    WINDOW = 8 << 20
    LEAD = 64 << 20

    def __init__(self, path: Path, size: int, hasher: Any):
        self.hasher, self.size = hasher, size
        self.hashed = 0
        self.error: BaseException | None = None
        self._scan_pos = 0
        self._stop = False
        self._waiting = False
        self._cond = threading.Condition()
        self._fh = path.open("rb", buffering=0)
        self._thread = threading.Thread(target=self._run, name="vifuse-sha256", daemon=True)
        self._thread.start()

    def progress(self, pos: int) -> None:
        """The scan has read up to ``pos``."""
        self._scan_pos = pos
        if self._waiting:
            with self._cond:
                self._cond.notify()

    def _run(self) -> None:
        try:
            fd = self._fh.fileno()
            view = memoryview(bytearray(self.WINDOW))
            pos = 0
            while pos < self.size:
                n = min(self.WINDOW, self.size - pos)
                with self._cond:
                    while not self._stop and pos + n > self._scan_pos + self.LEAD:
                        self._waiting = True
                        self._cond.wait(0.05)
                    self._waiting = False
                if self._stop or os.fstat(fd).st_size < pos + n:
                    return
                # pread into one reused buffer rather than mmap: a file cut while a mapped window is
                # hashed would kill the process with SIGBUS, with no message; a short read just stops.
                got = os.preadv(fd, [view[:n]], pos)
                if got < n:
                    return
                self.hasher.update(view[:n])
                pos += n
                self.hashed = pos
        except BaseException as exc:  # reported by finish(): the caller then hashes apart
            self.error = exc
        finally:
            self._fh.close()

    def release(self) -> None:
        """The scan is over: hash the rest of the file without waiting for it."""
        with self._cond:
            self._scan_pos = self.size + self.LEAD
            self._cond.notify()

    def finish(self) -> bool:
        """Wait for the hash of the whole file; True if every byte was hashed."""
        self.release()
        self._thread.join()
        return self.error is None and self.hashed == self.size

    def cancel(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join()


class _CorruptInner(Exception):
    pass
