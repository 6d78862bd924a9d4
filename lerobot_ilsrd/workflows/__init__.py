"""The jobs that run the tools end to end: the demo (`make demo`), the demo per training seed
(`make demo-seeds`), DAgger (`ilsrd-dagger`) and the performance figures (`make bench`)."""
