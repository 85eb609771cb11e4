"""The drive log: an MCAP file of JSON messages on the topics of :mod:`service.drivelog.topics`.

Split by concern: :mod:`.records` (record layout, JSON encoding), :mod:`.mcapfile`
(the record layer of a chunked file), :mod:`.writer`, :mod:`.chunks` (chunks read
back and checked) and :mod:`.reader` (summary, index, salvage).

:class:`DriveLogWriter` has the lifecycle of mcap's :class:`~mcap.writer.Writer`
(start → register → add → finish) as a context manager, and bounds what a
crash can lose: a background thread ends the open chunk and fsyncs the file
every ``flush_interval_s`` of wall-clock time, and a chunk is also ended (and
synced) as soon as it reaches ``chunk_size``. In the simulator's logs
(``binary_chunks``) the messages of the binary topics (raw frames, column blocks:
:data:`service.drivelog.topics.RAW_TOPICS`, :data:`service.drivelog.topics.COLUMN_TOPICS`) go into
chunks of their own, so that ``analyze``, which reads only those, decompresses a
tenth of the file. A process killed with SIGKILL
therefore loses at most the last ``flush_interval_s`` of messages; a power
cut, that plus one fsync.

The file is laid out exactly as mcap's ``Writer`` lays it out (schema and
channel records in the chunk after their registration, a message index per
channel after each chunk, metadata outside chunks, the summary with repeated
schemas and channels, statistics, chunk and metadata indexes and summary
offsets), and every record but the message records is written by mcap's own
record classes (:mod:`mcap.records`); with lz4 or no compression the bytes
are mcap's (a test). Message records are packed here in bulk:
``Writer.add_message`` builds a dataclass and makes six ``struct.pack`` calls
per record and an index entry as a tuple, a large share of the simulator's time
budget at its 510 messages per simulated second; here it is one ``struct.pack``
and a few list appends. zstd runs at level 1, not mcap's 3: on drive logs it is
faster and compresses better. Messages are JSON by orjson, many times faster than
the stdlib encoder. (The measured figures: docs/studies.md.)
:meth:`DriveLogWriter.write_many` appends a batch under one lock, and
:meth:`DriveLogWriter.write_encoded` a batch already encoded by
:func:`encode_json`.

:class:`DriveLogReader` reads a finished file through its summary and chunk
index, and salvages an unfinished, truncated or damaged one by a sequential
scan: every complete chunk that passes its CRC is returned, a ``logging``
warning says how much was recovered, and truncation never raises.
:func:`read_topic_arrays` is the bulk path for offline analysis (one topic,
NumPy columns); in a finished file it picks that topic's messages out of each
chunk through the message indexes instead of walking every record.

Times: ``log_time_ns`` is integer nanoseconds on the caller's timebase
(monotonic for the service); message fields follow CLI.md (SI units).
"""

from service.drivelog.reader import DriveLogReader, read_topic_arrays
from service.drivelog.records import MAGIC, Compression, encode_json
from service.drivelog.writer import DriveLogWriter

__all__ = [
    "MAGIC",
    "Compression",
    "DriveLogReader",
    "DriveLogWriter",
    "encode_json",
    "read_topic_arrays",
]
