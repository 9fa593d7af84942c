"""The tooling: configuration, sweeps, results store, reports, benchmarks and the CLI."""
