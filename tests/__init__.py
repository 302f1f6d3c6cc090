"""rc-hil's test suite, a package so that its harnesses import as ``tests.<module>``.

The benchmarks reuse some of them (``tests.netns_harness``), and the tests some benchmarks
(``benchmarks.fuzz_load``, ``benchmarks.soak``); both run from the repository root.
"""
