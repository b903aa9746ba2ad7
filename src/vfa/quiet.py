"""Third-party log noise off the terminal (``vfa`` without ``--verbose``).

MediaPipe, TensorFlow Lite and absl/glog write their own log lines straight to file descriptor 2
from C++ ("INFO: Created TensorFlow Lite XNNPACK delegate for CPU.", "W0000 00:00:... 
inference_feedback_manager.cc:114] ..."), where Python cannot reach them. :func:`native_stderr_filtered`
points descriptor 2 at a pipe whose reader thread drops those lines and forwards every other
line to the real stderr; Python's own ``sys.stderr`` (our messages, warnings, progress bars)
keeps writing to the real stderr directly.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
from typing import Iterator

#: one line of third-party logging: glog/absl (``W0000 00:00:1797438311.938528   15398 file.cc:114] ...``),
#: TFLite's and absl's plain prefixes
NOISE = re.compile(
    rb"^(?:[IWEF]\d{4} \d\d:\d\d:\d+\.\d+ +\d+ [^ \]]+:\d+\]"
    rb"|INFO: Created TensorFlow Lite"
    rb"|INFO: TfLite"
    rb"|WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR"
    rb"|WARNING: Logging before InitGoogleLogging\(\)"
    rb")"
)


def is_noise(line: bytes) -> bool:
    return NOISE.match(line.lstrip(b"\r")) is not None


@contextlib.contextmanager
def native_stderr_filtered() -> Iterator[None]:
    """Within the block, third-party C++ log lines written to fd 2 are dropped (see module doc)."""
    try:
        sys.stderr.flush()
        real_fd = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no usable fd 2: nothing to filter
        yield
        return
    read_fd, write_fd = os.pipe()
    old_stderr = sys.stderr
    real = os.fdopen(real_fd, "w", buffering=1, encoding=getattr(old_stderr, "encoding", None) or "utf-8",
                     errors="backslashreplace", closefd=False)

    def pump():
        pending = b""
        with os.fdopen(read_fd, "rb", buffering=0) as src:
            while True:
                chunk = src.read(65536)
                if not chunk:
                    break
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    if not is_noise(line):
                        os.write(real_fd, line + b"\n")
        if pending and not is_noise(pending):
            os.write(real_fd, pending)

    thread = threading.Thread(target=pump, name="vfa-stderr-filter", daemon=True)
    thread.start()
    os.dup2(write_fd, 2)
    os.close(write_fd)
    sys.stderr = real
    try:
        yield
    finally:
        try:
            real.flush()
        finally:
            sys.stderr = old_stderr
            os.dup2(real_fd, 2)  # closes the pipe's last write end: the reader drains and ends
            thread.join(timeout=5)
            real.close()
            os.close(real_fd)
