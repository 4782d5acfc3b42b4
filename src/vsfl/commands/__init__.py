"""CLI command modules; each defines `register(app)` and/or `register_bench(bench_app)`."""
