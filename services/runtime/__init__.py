"""The Zenoh runtime: the one place that imports zenoh."""
