"""Reading a user's text file (a recorded run, a sidecar, an effect-parameter or suite file).

Every such file is UTF-8.  A spreadsheet's byte-order mark is dropped; a file
that is not UTF-8 (binary, or Latin-1 text with a degree sign) or cannot be
read raises :class:`TextFileError`, a ``ValueError`` whose one-line message
names the file and the first bad byte, so a command line can print it and
exit with status 2.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "x.csv"
>>> _ = p.write_bytes(b"\\xef\\xbb\\xbft,v\\n")
>>> read_text(p)
't,v\\n'
>>> _ = p.write_bytes("t,v\\n0,12\\xb0".encode("latin-1"))
>>> try:
...     read_text(p)
... except TextFileError as e:
...     print(e.fault)
not UTF-8 text (byte 0xb0 at byte 8): save it as UTF-8 (a binary file or Latin-1 text is refused)
"""

from __future__ import annotations

from pathlib import Path


class TextFileError(ValueError):
    """A text file that cannot be read as UTF-8; ``fault`` is the message without the file name."""

    def __init__(self, path, fault: str):
        self.path, self.fault = str(path), fault
        super().__init__(f"{self.path}: {fault}")


def read_text(path: str | Path) -> str:
    """The contents of ``path`` decoded as UTF-8 (byte-order mark dropped); :class:`TextFileError` if not."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise TextFileError(p, f"cannot be read ({e.strerror or e})") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise TextFileError(
            p,
            f"not UTF-8 text (byte 0x{raw[e.start]:02x} at byte {e.start}): save it as UTF-8 "
            "(a binary file or Latin-1 text is refused)",
        ) from None


def read_json_or_yaml(path: str | Path):
    """The parsed contents of a ``.json`` file (JSON) or any other (YAML, ``safe_load``); ``ValueError`` naming it."""
    import json

    p = Path(path)
    text = read_text(p)
    is_json = p.suffix.lower() == ".json"
    try:
        if is_json:
            return json.loads(text)
        import yaml

        return yaml.safe_load(text)
    except Exception as e:  # noqa: BLE001 - any parse error is the file's fault
        raise ValueError(f"{p}: not valid {'JSON' if is_json else 'YAML'}: {e}") from None
