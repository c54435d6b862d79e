"""Benchmarks: question selection, a turn's latency across processes, many sessions, the
recorder's throughput; the protocol client the cross-process ones share."""
