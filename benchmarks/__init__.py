"""rc-hil's benchmarks, a package: run each from the repository root as ``python -m benchmarks.<name>``.

They share helpers by import (``benchmarks.bench_loop.process_cpu_s``), reuse the tests' harnesses
(``tests.netns_harness``), and two are run by the tests (``benchmarks.fuzz_load``, ``benchmarks.soak``).
"""
