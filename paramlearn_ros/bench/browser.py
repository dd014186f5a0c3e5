"""Headless Chromium on a page of 127.0.0.1, driven over the DevTools protocol.

Debian's ``chromium``: swiftshader (no GPU), every host but 127.0.0.1 resolving to nothing,
a fresh profile per browser; the page's websocket (``--remote-debugging-port``) on
127.0.0.1. Used by ``paramlearn bench view`` and ``test/ros/test_view.py``.
"""

import json
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

from .processes import cpu_seconds, stop

START_TIMEOUT = 90.0  # [s] the browser and its page come up (a loaded machine)
PAGE_SETTLE_S = 3.0  # [s] after the canvas appears: the scene fades in, the first
# compile of its shaders is done (not the page's steady frame rate)
WIDTH, HEIGHT = 1280, 800  # [px] the browser window
PAGE_DRAWN = "document.querySelector('canvas') !== null"


def chromium():
    for name in ('chromium', 'chromium-browser'):
        if shutil.which(name):
            return shutil.which(name)
    raise RuntimeError('headless Chromium is needed: apt-get install chromium (.ci/run does)')


class Browser:
    """Headless Chromium on ``url`` (swiftshader, no request leaves 127.0.0.1), its page
    driven over the DevTools protocol; its output goes to ``log`` (a binary file), with
    ``flags`` added to its command line."""

    def __init__(self, url, log, flags=()):
        from websockets.sync.client import connect  # viser's dependency
        self._profile = tempfile.TemporaryDirectory(prefix='paramlearn-chromium-')
        self.process = subprocess.Popen(
            [chromium(), '--headless', '--no-sandbox', '--use-gl=angle',
             '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
             '--disable-background-networking', '--disable-component-update',
             '--disable-sync', '--no-first-run', f'--user-data-dir={self._profile.name}',
             '--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1',
             '--remote-debugging-address=127.0.0.1', '--remote-debugging-port=0',
             f'--window-size={WIDTH},{HEIGHT}', *flags, url],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self._socket, self._id = None, 0
        try:
            port = self._devtools_port()
            self._socket = connect(self._page_socket(port), max_size=None,
                                   open_timeout=START_TIMEOUT)
        except BaseException:
            self.close()
            raise

    def _devtools_port(self):
        """The DevTools port Chromium chose (``DevToolsActivePort`` in its profile)."""
        active = Path(self._profile.name) / 'DevToolsActivePort'
        deadline = time.monotonic() + START_TIMEOUT
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f'chromium exited ({self.process.returncode})')
            lines = active.read_text().split() if active.is_file() else []
            if lines:
                return int(lines[0])
            time.sleep(0.1)
        raise RuntimeError(f'chromium opened no DevTools port within {START_TIMEOUT:g} s')

    @staticmethod
    def _page_socket(port):
        deadline = time.monotonic() + START_TIMEOUT
        while time.monotonic() < deadline:
            with urllib.request.urlopen(f'http://127.0.0.1:{port}/json/list', timeout=5.0) \
                    as answer:
                pages = [t for t in json.load(answer) if t.get('type') == 'page']
            if pages:
                return pages[0]['webSocketDebuggerUrl']
            time.sleep(0.1)
        raise RuntimeError('chromium shows no page')

    def _call(self, method, params, timeout):
        """The result of one DevTools command on the page (events meanwhile are dropped);
        RuntimeError on its error or after ``timeout`` [s]."""
        self._id += 1
        self._socket.send(json.dumps({'id': self._id, 'method': method, 'params': params}))
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RuntimeError(f'the page did not answer {method} within {timeout:g} s')
            message = json.loads(self._socket.recv(timeout=left))
            if message.get('id') != self._id:
                continue  # an event
            if 'error' in message:
                raise RuntimeError(f"DevTools: {message['error']}")
            return message['result']

    def evaluate(self, expression, timeout=30.0):
        """The value of a JavaScript expression in the page (JSON-serialisable)."""
        result = self._call('Runtime.evaluate', {
            'expression': expression, 'returnByValue': True, 'awaitPromise': True}, timeout)
        if 'exceptionDetails' in result:
            raise RuntimeError(f"the page: {result['exceptionDetails'].get('text')}")
        return result['result'].get('value')

    def resize(self, width=WIDTH, height=HEIGHT, timeout=30.0):
        """The page's viewport set to ``width`` x ``height`` [px] (the window's is smaller by
        its frame)."""
        self._call('Emulation.setDeviceMetricsOverride', {
            'width': width, 'height': height, 'deviceScaleFactor': 1, 'mobile': False}, timeout)

    def screenshot(self, timeout=60.0):
        """The page as it is drawn now: PNG bytes of the viewport (WIDTH x HEIGHT)."""
        import base64
        result = self._call('Page.captureScreenshot', {'format': 'png'}, timeout)
        return base64.b64decode(result['data'])

    def wait_drawn(self, timeout=START_TIMEOUT):
        """Until the page has its canvas (then PAGE_SETTLE_S more); RuntimeError after
        ``timeout``."""
        deadline = time.monotonic() + timeout
        while not self.evaluate(PAGE_DRAWN):
            if time.monotonic() > deadline:
                raise RuntimeError(f'the page drew no canvas within {timeout:g} s')
            time.sleep(0.2)
        time.sleep(PAGE_SETTLE_S)

    def cpu_s(self):
        return cpu_seconds(session=self.process.pid)

    def close(self):
        if self._socket is not None:
            self._socket.close()
        stop(self.process, signal.SIGTERM, group=True)
        self._profile.cleanup()
