"""Fetch one URL into one file, checked against a sha256 pin, never leaving a partial file.

Used by the split files (:mod:`dnet_jax.data.split_files`, full 64-hex pins) and the torchvision
ImageNet weights (:func:`dnet_jax.weights.from_torch.resolve_imagenet_weights`, 8-hex prefixes taken from
the file names, as ``torch.hub``'s ``check_hash`` does).
"""

from __future__ import annotations

import hashlib
import http.client
import os
import string
import sys
import tempfile
import urllib.error
import urllib.request
from pathlib import Path

from tqdm import tqdm

__all__ = ["ChecksumError", "DownloadError", "fetch", "sha256_file", "sha256_matches"]

CHUNK = 1 << 20  # bytes read, hashed and written at a time


class DownloadError(OSError):
    """The URL could not be fetched (refused, DNS, timeout, HTTP error, truncated body); one
    line naming the URL and the reason."""


class ChecksumError(ValueError):
    """The fetched bytes do not match the pin; one line naming the URL and both digests."""


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 digest of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_pin(sha256: str) -> str:
    pin = sha256.lower()
    if len(pin) < 8 or len(pin) > 64 or any(c not in string.hexdigits for c in pin):
        raise ValueError(f"sha256 pin {sha256!r} is not 8 to 64 hex digits")
    return pin


def sha256_matches(digest: str, sha256: str) -> bool:
    """Whether the hex ``digest`` matches the pin ``sha256``: a full 64-hex digest, or a prefix
    of at least 8 hex digits that the digest must start with."""
    return digest.lower().startswith(_check_pin(sha256))


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def fetch(
    url: str, dest: str | os.PathLike, sha256: str, *, timeout: float = 60.0, progress: bool = False
) -> Path:
    """Download ``url`` to ``dest``, checking the sha256 of the bytes against ``sha256``.

    The bytes go to a temporary ``.<name>.*.part`` beside ``dest``, renamed onto it only once
    complete and verified; on any failure it is removed. See docs/data.md.

    Args:
      url: ``http(s)://`` or ``file://`` URL.
      dest: the file to write; its folder is created.
      sha256: a full hex digest or a prefix of at least 8 hex digits the digest must start with.
      timeout: seconds for the connection and for each read.
      progress: show a tqdm bar (bytes, on stderr).
    Returns:
      ``dest`` as a Path.
    Raises:
      DownloadError (an OSError): refused, DNS failure, timeout, HTTP error, short body.
      ChecksumError (a ValueError): the digest does not match the pin.
    """
    pin = _check_pin(sha256)
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            length = r.headers.get("Content-Length")
            total = int(length) if length and length.isdigit() else None
            h = hashlib.sha256()
            got = 0
            with (
                tempfile.NamedTemporaryFile(
                    dir=dest.parent, prefix=f".{dest.name}.", suffix=".part", delete=False
                ) as f,
                tqdm(
                    total=total,
                    desc=dest.name,
                    unit="B",
                    unit_scale=True,
                    unit_divisor=1024,
                    file=sys.stderr,
                    disable=not progress,
                    leave=False,
                ) as bar,
            ):
                tmp = Path(f.name)
                for chunk in iter(lambda: r.read(CHUNK), b""):
                    h.update(chunk)
                    f.write(chunk)
                    got += len(chunk)
                    bar.update(len(chunk))
                f.flush()
                os.fsync(f.fileno())
        if total is not None and got != total:
            raise DownloadError(f"could not fetch {url}: got {got} of {total} bytes")
        digest = h.hexdigest()
        if not digest.startswith(pin):
            what = f"the pinned {pin}" if len(pin) == 64 else f"the pinned prefix {pin}"
            raise ChecksumError(f"{url}: sha256 {digest} does not match {what}")
        os.replace(tmp, dest)
        tmp = None
        return dest
    except (DownloadError, ChecksumError):
        raise
    except (urllib.error.URLError, http.client.HTTPException, OSError, ValueError) as e:
        # URLError/HTTPError (refused, DNS, HTTP status), TimeoutError, IncompleteRead, bad URL
        raise DownloadError(f"could not fetch {url}: {_one_line(e)}") from None
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
