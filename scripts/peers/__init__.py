"""Other tools run beside nearrigid by the benchmarks (never imported by ``nearrigid`` or ``pipeline``)."""
