"""The kit every service is built from, transport-free: the Bus protocol and the in-process
bus, the boundary (payload limits, refusals), stream ordering, the worker loop, a service's
process (serve_process) and its stop signal, atomic files, logging set-up, defaults and
versions. Imports only `taskpref.schemas` and itself
(docs/development.md, "Layers"); `taskpref.services.runtime` gives the Zenoh bus.
"""
