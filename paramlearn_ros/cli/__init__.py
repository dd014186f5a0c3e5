"""The ``paramlearn`` command line: bring the system up, send goals, run benchmarks.

:mod:`.main` is the parser and the entry point; the commands, the client, the benches and
the plots build on ``paramlearn_ros.core`` and ``paramlearn_ros.nodes``, never the reverse.
"""
