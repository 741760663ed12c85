#!/usr/bin/env python3
"""Opens a wakeline trial file with Python's `mcap` package and prints its channels (topic,
message encoding, schema and its encoding, message count), metadata and the first pressure sample.

    .venv/bin/python tools/show_mcap.py wakeline-data/follower/<trial>.mcap
"""

import json
import sys

from mcap.reader import make_reader


def main(path: str) -> int:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            print(f"{path}: no summary (unfinished file?)", file=sys.stderr)
            return 1
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        print(f"{path}: {summary.statistics.message_count if summary.statistics else '?'} messages")
        print(f"{'topic':<36} {'message encoding':<17} {'schema':<26} {'schema encoding':<16} messages")
        for cid, c in sorted(summary.channels.items()):
            s = summary.schemas.get(c.schema_id)
            print(f"{c.topic:<36} {c.message_encoding:<17} {s.name if s else '-':<26} {s.encoding if s else '-':<16} {counts.get(cid, 0)}")
        for m in reader.iter_metadata():
            print(f"metadata {m.name}: {json.dumps(dict(m.metadata), sort_keys=True)}")
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.topic.endswith("/all/pressure"):
                print(f"first pressure sample: {msg.data.decode()}")
                break
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
