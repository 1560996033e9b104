"""Images in: OpenCV reads, with libjpeg's warnings kept off the terminal."""
import os
import sys
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def _native_stderr_silenced():
    """libjpeg prints "Premature end of JPEG file" and the like straight to
    file descriptor 2; a command's stderr is for its one error line."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def read_bgr(path):
    """BGR uint8 image at `path`, or None where it is missing or unreadable."""
    import cv2
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with _native_stderr_silenced():
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    except cv2.error:
        return None
    return img


def jpeg_base64(img, quality=85):
    """Base64 JPEG of a BGR image (reports embed JPEG: no zlib, see angtri/__init__)."""
    import base64
    import cv2
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return base64.b64encode(buf.tobytes()).decode() if ok else ""
