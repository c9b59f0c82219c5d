"""Drivers above `kdto.solve`: a stream of problems through fixed batch slots (`stream`),
a batch sharded over devices, in resumable chunks (`sharded`), and the chunk store both use
(`store`)."""

from kdto.batching.sharded import initialize, pad_batch, resolve_devices, solve_sharded
