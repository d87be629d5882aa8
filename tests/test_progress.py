"""torchrl_cplan.progress: bars that refresh rarely when their stream is a log file, as usual on a terminal."""

import io
import time

from tqdm import tqdm

from torchrl_cplan.progress import progress_bar


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _refreshes(make, stream, updates=40, pause=0.01):
    with make(total=updates, file=stream) as bar:
        for _ in range(updates):
            time.sleep(pause)
            bar.update(1)
    return stream.getvalue().count("\r")


def test_log_file_gets_few_lines():
    plain = _refreshes(tqdm, io.StringIO())
    logged = _refreshes(lambda **kw: progress_bar(log_interval=60, **kw), io.StringIO())
    assert plain >= 3  # tqdm refreshes every 0.1 s: a line per refresh in a file
    assert logged == 2  # the opening line and the final one


def test_terminal_keeps_tqdm_defaults(monkeypatch):
    monkeypatch.setenv("TORCHRL_CPLAN_PROGRESS_INTERVAL", "60")
    assert _refreshes(progress_bar, _Terminal()) >= 3
    bar = progress_bar(total=1, file=io.StringIO())  # the interval comes from the environment variable
    assert bar.mininterval == 60
    bar.close()
