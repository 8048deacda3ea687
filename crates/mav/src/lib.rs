//! MAVLink ingest: connections, QGroundControl .tlog files, time sync, and a time-indexed vehicle pose buffer.
