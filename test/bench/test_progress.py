"""The benchmarks' progress bars: drawn on a terminal, nothing at all when piped."""

import io

from paramlearn_ros.bench.progress import Steps, progress


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_on_a_terminal_and_nothing_when_piped():
    for stream, drawn in ((Terminal(), True), (io.StringIO(), False)):
        assert list(progress(range(3), 'bench test', stream=stream)) == [0, 1, 2]
        assert ('bench test' in stream.getvalue()) == drawn
        assert ('0/3' in stream.getvalue()) == drawn


def test_steps_name_each_step_and_write_lines_either_way():
    for stream, drawn in ((Terminal(), True), (io.StringIO(), False)):
        with Steps(2, 'bench steps', stream=stream) as steps:
            steps.begin('first')
            steps.write('a line of the report')
            steps.begin('second')
        out = stream.getvalue()
        assert 'a line of the report\n' in out
        assert ('second' in out and '1/2' in out) == drawn
        assert ('bench steps' in out) == drawn
