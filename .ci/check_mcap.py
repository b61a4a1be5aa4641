"""Independent check of toolcal session logs: read each file with
the Python `mcap` package (not toolcal's reader) and validate every JSON
message against the JSON Schema its channel carries, with `jsonschema`."""
import json
import sys

import jsonschema
from mcap.reader import make_reader

EXPECTED_TOPICS = {"/tf", "/scene", "/calibration/result", "/rapid/tooldata", "/events", "/log",
                   "/vision/flange_circle", "/vision/barrel_cylinder", "/fit/flange_circle", "/fit/barrel_cylinder"}


def check(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        counts = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema", (channel.topic, schema.encoding)
            assert channel.message_encoding == "json", channel.topic
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        attachments = [a.name for a in reader.iter_attachments()]
        metadata = [m.name for m in reader.iter_metadata()]
    missing = EXPECTED_TOPICS - counts.keys()
    assert not missing, f"{path}: missing topics {sorted(missing)}"
    assert "measurement.toml" in attachments, attachments
    assert {"toolcal", "configuration", "attachments"} <= set(metadata), metadata
    print(f"{path}: {sum(counts.values())} messages on {len(counts)} topics valid; attachments {attachments}")


if __name__ == "__main__":
    for p in sys.argv[1:]:
        check(p)
    print(f"session logs checked independently: {len(sys.argv) - 1} file(s), every message valid")
