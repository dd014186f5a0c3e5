"""Progress bars of the benchmarks: a tqdm bar on stderr when it is a terminal, nothing at all
when it is not (piped, redirected, CI), so that a bench's output is its report only."""

import sys

from tqdm import tqdm


def _terminal(stream):
    isatty = getattr(stream, 'isatty', None)
    return bool(isatty and isatty())


def progress(iterable, desc, total=None, stream=None):
    """``iterable`` with a bar named ``desc`` while it is consumed (``total``: its length,
    when it has none)."""
    stream = sys.stderr if stream is None else stream
    return tqdm(iterable, desc=desc, total=total, file=stream, leave=False,
                disable=not _terminal(stream), dynamic_ncols=True)


class Steps:
    """A bar of ``total`` named steps: :meth:`begin` ends the step in hand and names the
    next; :meth:`write` prints a line above the bar (to ``stream`` when there is no bar)."""

    def __init__(self, total, desc, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.bar = tqdm(total=total, desc=desc, file=self.stream, leave=False,
                        disable=not _terminal(self.stream), dynamic_ncols=True)
        self._started = False

    def begin(self, text):
        if self._started:
            self.bar.update(1)
        self._started = True
        self.bar.set_postfix_str(text, refresh=True)

    def write(self, text):
        if self.bar.disable:
            print(text, file=self.stream, flush=True)
        else:
            self.bar.write(text, file=self.stream)

    def close(self):
        if self._started:
            self.bar.update(1)
        self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
