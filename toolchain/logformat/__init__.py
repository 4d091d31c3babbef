"""The drive-log format (MCAP + JSON + jsonschema): topics, writer, reader, checks."""
