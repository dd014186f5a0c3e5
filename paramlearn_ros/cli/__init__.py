"""The ``paramlearn`` command line: bring the system up, send goals, run benchmarks.

:mod:`.main` is the parser and the entry point; the commands and the client build on
``paramlearn_ros.core`` and ``paramlearn_ros.nodes``, never the reverse. The benches of
``paramlearn bench`` live in ``paramlearn_ros.bench``.
"""
