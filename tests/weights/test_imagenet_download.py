"""``--weights_init pretrained`` without a local file: torchvision's ImageNet file is downloaded
into the cache, sha256-prefix-checked, and an offline machine fails with one line.

A stdlib HTTP server on 127.0.0.1 (ephemeral port, in a thread) serves small fake files; the
truth the tests compare against is hashlib of the served bytes and the server's request count.
"""

from __future__ import annotations

import hashlib
import http.server
import socket
import threading
import time
from pathlib import Path

import pytest

from dnet_jax import train
from dnet_jax.training import start

from dnet_jax.data import download

from dnet_jax.weights import from_torch
from dnet_jax.config import IMAGENET_CACHE_ENV, IMAGENET_ENV, IMAGENET_URL_ENV, Config

PAYLOAD = hashlib.sha512(b"not really a resnet").digest() * 300  # 19 200 bytes
GOOD8 = hashlib.sha256(PAYLOAD).hexdigest()[:8]
BAD8 = "0" * 8 if not GOOD8.startswith("0") else "f" * 8


class Server:
    """Serves ``files`` ({url path: bytes}); counts requests per path; 404 for anything else.
    ``short``: paths whose body is cut to half its announced Content-Length; ``delay``: seconds
    to wait before answering."""

    def __init__(self):
        self.files: dict[str, bytes] = {}
        self.short: set[str] = set()
        self.delay = 0.0
        self.closing = threading.Event()
        self.requests: dict[str, int] = {}
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                outer.requests[self.path] = outer.requests.get(self.path, 0) + 1
                if outer.closing.wait(outer.delay):
                    return  # the test is over: the client has long gone
                body = outer.files.get(self.path)
                if body is None:
                    self.send_error(404, "File not found")
                    return
                self.send_response(200)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body[: len(body) // 2] if self.path in outer.short else body)

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/models/"
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
        )
        self.thread.start()

    def close(self):
        self.closing.set()
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(autouse=True)
def no_proxy_no_env(monkeypatch):
    """Requests to 127.0.0.1 go direct; the user's ImageNet settings do not leak in."""
    for var in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    for var in (IMAGENET_ENV, IMAGENET_CACHE_ENV, IMAGENET_URL_ENV):
        monkeypatch.delenv(var, raising=False)


@pytest.fixture
def server():
    s = Server()
    yield s
    s.close()


@pytest.fixture
def refused_url():
    """A URL on a port that is bound but not listening: connecting is refused at once."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    yield f"http://127.0.0.1:{sock.getsockname()[1]}/models/"
    sock.close()


def serve_as_resnet18(monkeypatch, server: Server, prefix: str) -> str:
    """Serve PAYLOAD as ``resnet18-<prefix>.pth`` and make it the file convert asks for."""
    name = f"resnet18-{prefix}.pth"
    monkeypatch.setitem(from_torch.IMAGENET_FILES, 18, name)
    server.files["/models/" + name] = PAYLOAD
    return name


def one_error_line(exc: BaseException) -> str:
    msg = str(exc)
    assert "\n" not in msg, msg
    assert "--imagenet_weights" in msg and "--weights_init scratch" in msg, msg
    return msg


def test_torchvision_file_names_carry_their_hash_prefix():
    assert from_torch.IMAGENET_BASE_URL == "https://download.pytorch.org/models/"
    assert from_torch.IMAGENET_FILES == {
        18: "resnet18-f37072fd.pth",
        34: "resnet34-b627a593.pth",
        50: "resnet50-0676ba61.pth",
        101: "resnet101-63fe2227.pth",
        152: "resnet152-394f9c45.pth",
    }
    assert download.sha256_matches("f37072fd" + "0" * 56, "f37072fd")
    assert not download.sha256_matches("f37072fe" + "0" * 56, "f37072fd")
    with pytest.raises(ValueError, match="8 to 64 hex"):
        download.sha256_matches("00", "abc")  # a short pin would accept almost anything


def test_download_caches_and_is_not_repeated(server, monkeypatch, tmp_path, capsys):
    name = serve_as_resnet18(monkeypatch, server, GOOD8)
    cache = tmp_path / "cache"
    got = from_torch.fetch_imagenet_weights(18, cache_dir=cache, base_url=server.url, progress=True)
    assert got == cache / name
    assert hashlib.sha256(got.read_bytes()).hexdigest() == hashlib.sha256(PAYLOAD).hexdigest()
    assert server.requests == {"/models/" + name: 1}
    assert sorted(p.name for p in cache.iterdir()) == [name]  # no temporary file left
    # second call, through the environment variables and resolve_imagenet_weights: from the cache
    monkeypatch.setenv(IMAGENET_CACHE_ENV, str(cache))
    monkeypatch.setenv(IMAGENET_URL_ENV, server.url)
    assert from_torch.resolve_imagenet_weights(None, 18, progress=False) == cache / name
    assert server.requests == {"/models/" + name: 1}
    # a cached file that no longer matches its prefix is downloaded again
    got.write_bytes(b"bit rot")
    assert from_torch.resolve_imagenet_weights(None, 18, progress=False).read_bytes() == PAYLOAD
    assert server.requests == {"/models/" + name: 2}
    # a local file still wins, and is not fetched
    local = tmp_path / "mine.pth"
    local.write_bytes(b"x")
    assert from_torch.resolve_imagenet_weights(str(local), 18) == local
    assert server.requests == {"/models/" + name: 2}


def test_hash_mismatch_one_line_and_no_file(server, monkeypatch, tmp_path):
    name = serve_as_resnet18(monkeypatch, server, BAD8)
    cache = tmp_path / "cache"
    with pytest.raises(FileNotFoundError) as e:
        from_torch.fetch_imagenet_weights(18, cache_dir=cache, base_url=server.url, progress=False)
    msg = one_error_line(e.value)
    assert f"does not match the pinned prefix {BAD8}" in msg
    assert hashlib.sha256(PAYLOAD).hexdigest() in msg  # the digest actually received
    assert server.requests == {"/models/" + name: 1}
    assert list(cache.iterdir()) == []


def test_refused_connection_one_line_and_no_file(refused_url, tmp_path):
    cache = tmp_path / "cache"
    t0 = time.monotonic()
    with pytest.raises(FileNotFoundError) as e:
        from_torch.fetch_imagenet_weights(18, cache_dir=cache, base_url=refused_url, progress=False)
    assert time.monotonic() - t0 < 10
    msg = one_error_line(e.value)
    assert refused_url + "resnet18-f37072fd.pth" in msg and "refused" in msg.lower(), msg
    assert not cache.exists() or list(cache.iterdir()) == []


def test_http_404_one_line_and_no_file(server, tmp_path):
    cache = tmp_path / "cache"
    with pytest.raises(FileNotFoundError) as e:
        from_torch.fetch_imagenet_weights(18, cache_dir=cache, base_url=server.url, progress=False)
    msg = one_error_line(e.value)
    assert "404" in msg
    assert server.requests == {"/models/resnet18-f37072fd.pth": 1}
    assert list(cache.iterdir()) == []


def test_timeout_one_line_and_no_file(server, monkeypatch, tmp_path):
    serve_as_resnet18(monkeypatch, server, GOOD8)
    server.delay = 2.0
    cache = tmp_path / "cache"
    t0 = time.monotonic()
    with pytest.raises(FileNotFoundError) as e:
        from_torch.fetch_imagenet_weights(
            18, cache_dir=cache, base_url=server.url, progress=False, timeout=0.3
        )
    assert time.monotonic() - t0 < 1.9  # gave up before the server answered
    assert "timed out" in one_error_line(e.value)
    assert list(cache.iterdir()) == []


def test_truncated_body_leaves_no_partial_file(server, tmp_path):
    dest = tmp_path / "d" / "blob.bin"
    server.files["/models/blob.bin"] = PAYLOAD
    server.short.add("/models/blob.bin")
    with pytest.raises(download.DownloadError, match="could not fetch .*blob.bin"):
        download.fetch(server.url + "blob.bin", dest, hashlib.sha256(PAYLOAD).hexdigest())
    assert list(dest.parent.iterdir()) == []
    # the same bytes in full, against the full 64-hex pin
    server.short.clear()
    assert (
        download.fetch(server.url + "blob.bin", dest, hashlib.sha256(PAYLOAD).hexdigest()) == dest
    )
    assert dest.read_bytes() == PAYLOAD and sorted(dest.parent.iterdir()) == [dest]


def test_default_weights_init_pretrained_for_kitti_scratch_for_synthetic(refused_url, monkeypatch):
    monkeypatch.setenv(IMAGENET_URL_ENV, refused_url)
    assert Config.from_args([]).resolved_weights_init == "scratch"
    assert start.imagenet_weights_path(Config.from_args([])) is None  # no download tried
    assert Config.from_args(["--dataset", "kitti"]).resolved_weights_init == "pretrained"
    assert Config.from_args(["--dataset", "kitti_odom"]).resolved_weights_init == "pretrained"
    assert (
        Config.from_args(["--dataset", "kitti", "--weights_init", "scratch"]).resolved_weights_init
        == "scratch"
    )
    assert Config.from_args(["--weights_init", "pretrained"]).resolved_weights_init == "pretrained"


def test_train_offline_exits_2_with_one_line(refused_url, monkeypatch, tmp_path, capsys):
    """``--dataset kitti`` (pretrained by default) with no file and no network: exit 2 at start-up,
    before any network is built, with one line naming --imagenet_weights."""
    from dnet_jax.data import synthetic_kitti

    data = synthetic_kitti.generate(
        tmp_path / "kitti_like", drives=2, frames=4, height=64, width=192, seed=3, workers=1
    )
    monkeypatch.setenv(IMAGENET_URL_ENV, refused_url)
    monkeypatch.setenv(IMAGENET_CACHE_ENV, str(tmp_path / "cache"))
    built = []
    import dnet_jax.models.networks

    monkeypatch.setattr(dnet_jax.models.networks, "Networks", lambda *a, **k: built.append(1))
    t0 = time.monotonic()
    rc = train.main(
        [
            "--dataset",
            "kitti",
            "--data_path",
            str(data),
            "--split",
            "synthetic",
            "--splits_dir",
            str(Path(data) / "splits"),
            "--height",
            "64",
            "--width",
            "192",
            "--batch_size",
            "2",
            "--log_dir",
            str(tmp_path / "logs"),
            "--no_progress",
        ]
    )
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert sum(line.startswith("error:") for line in lines) == 1, err
    last = lines[-1]
    assert last.startswith("error: --weights_init pretrained: no ImageNet weights for resnet18"), (
        last
    )
    assert "--imagenet_weights" in last and "--weights_init scratch" in last and "refused" in last
    assert built == [] and elapsed < 60, (built, elapsed)
    assert list((tmp_path / "cache").iterdir()) == []
