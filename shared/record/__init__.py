"""Run records in MCAP: one channel per stream, JSON messages with JSON Schemas, metadata.

- :mod:`shared.record.mcap_writer`: :class:`RecordWriter` (crash-safe writing) and metadata helpers;
- :mod:`shared.record.mcap_reader`: :func:`read_record` (complete or truncated files);
- :mod:`shared.record.experiment_record`: ``record.mcap`` of an in-process experiment;
- :mod:`shared.transport.recorder`: recording the Zenoh streams of a distributed run;
- :mod:`shared.transport.player`: playing a record back onto Zenoh;
- :mod:`shared.record.report`: metrics and figures from a record;
- the commands ``teleop record``, ``teleop replay``, ``teleop report`` are :mod:`shared.cli.records`.

The format is described in docs/records.md.
"""
