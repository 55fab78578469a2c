"""The stitching worker: a process of its own (``process``), what it and the service say to
each other (``protocol``) and its driver in the service (``client``)."""

from .client import OutputFrame, WorkerClient

__all__ = ["OutputFrame", "WorkerClient"]
