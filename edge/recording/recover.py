"""``edge-recover FILE [-o OUT]``: rewrite a truncated recording (a killed process) into a valid MCAP.

Reads the file record by record up to the first incomplete one, keeps every schema, channel,
metadata and message of every complete chunk, and writes them to a new, finalised file (with
summary and index). The original is left untouched.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

log = logging.getLogger(__name__)


def recover(src: str | Path, dst: str | Path) -> dict:
    """Copy the readable prefix of ``src`` into a valid ``dst``; returns counts and where reading stopped."""
    src, dst = Path(src), Path(dst)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out_schema: dict[int, int] = {}
    out_channel: dict[int, int] = {}
    messages = 0
    stopped = None
    with open(src, "rb") as f, open(dst, "wb") as g:
        writer = Writer(g, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="transfusion-edge edge-recover")
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        continue
                    if ch.id not in out_channel:
                        if ch.schema_id and ch.schema_id not in out_schema:
                            s = schemas[ch.schema_id]
                            out_schema[ch.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                        out_channel[ch.id] = writer.register_channel(ch.topic, ch.message_encoding,
                                                                     out_schema.get(ch.schema_id, 0),
                                                                     dict(ch.metadata))
                    writer.add_message(out_channel[ch.id], record.log_time, record.data, record.publish_time,
                                       record.sequence)
                    messages += 1
        except Exception as exc:  # the truncated tail: an incomplete record or chunk
            stopped = f"{type(exc).__name__}: {exc}"
        writer.finish()
    return {"messages": messages, "channels": len(out_channel), "stopped": stopped, "output": str(dst)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edge-recover", description=__doc__.split("\n\n")[0])
    p.add_argument("file")
    p.add_argument("-o", "--out", help="default: FILE with .recovered.mcap")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    src = Path(args.file)
    if not src.is_file():
        log.error("%s: no such file", src)
        return 2
    dst = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    result = recover(src, dst)
    log.info("%s -> %s: %d messages on %d channels%s", src, dst, result["messages"], result["channels"],
             f" (stopped at: {result['stopped']})" if result["stopped"] else " (file was complete)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
