"""Container files: Dockerfile, .dockerignore, docker-compose.yml, deploy/nginx.conf, entrypoint.

No Docker engine is needed. The files are parsed and cross-checked against each other and
against the code they serve (the Makefile's SYSTEM_LIBS, ``app.config.Settings``, uvicorn's
keep-alive default); the health-check commands and the entrypoint are run for real against
local servers and folders; nginx is run for real on loopback when its binary is installed, and
``docker compose config`` when the Compose plugin is.
"""

from __future__ import annotations

import contextlib
import http.client
import importlib.util
import inspect
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml

from app.config import Settings
from app.store import ModelStore

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "docker-compose.yml"
NGINX_CONF = ROOT / "deploy" / "nginx.conf"
ENTRYPOINT = ROOT / "deploy" / "entrypoint.py"
STORE_PATH = "/srv/model_store"
SERVICE = "lidarseg"
SERVICE_PORT = 8000


# ------------------------------------------------------------------------------ parsers
@dataclass(frozen=True)
class Instruction:
    stage: int  # index of the FROM it belongs to (0-based)
    keyword: str  # upper case, e.g. "RUN"
    args: str  # the rest of the logical line, continuations joined


def parse_dockerfile(text: str) -> list[Instruction]:
    """Logical Dockerfile instructions: comment lines dropped, ``\\`` continuations joined."""
    out: list[Instruction] = []
    stage = -1
    buf = ""
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("#") or (not line and buf):
            continue  # Docker drops comment and empty lines, even inside a continuation
        if not line:
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        full = (buf + line).strip()
        buf = ""
        keyword, _, args = full.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            stage += 1
        out.append(Instruction(stage, keyword, args.strip()))
    return out


def final_stage(instrs: list[Instruction]) -> list[Instruction]:
    last = max(i.stage for i in instrs)
    return [i for i in instrs if i.stage == last]


def makefile_system_libs() -> list[str]:
    text = (ROOT / "Makefile").read_text()
    m = re.search(r"^SYSTEM_LIBS\s*:?=\s*(.*)$", text, re.MULTILINE)
    assert m, "the Makefile no longer defines SYSTEM_LIBS"
    return m.group(1).split()


def apt_packages(run_args: str) -> list[str]:
    """Package names of the ``apt-get install`` command inside one RUN instruction."""
    m = re.search(r"apt-get\s+install\s+(.*?)(?:&&|;|\|\||$)", run_args)
    assert m, f"no apt-get install in {run_args!r}"
    return [t for t in shlex.split(m.group(1)) if not t.startswith("-")]


@dataclass
class Directive:
    name: str
    args: list[str]
    block: list[Directive] | None = None

    def find(self, name: str) -> list[Directive]:
        return [d for d in self.block or [] if d.name == name]

    def one(self, name: str) -> Directive:
        found = self.find(name)
        assert len(found) == 1, f"expected one {name!r} in {self.name} {self.args}, got {found}"
        return found[0]

    def walk(self) -> Iterator[Directive]:
        for d in self.block or []:
            yield d
            yield from d.walk()


def parse_nginx(text: str) -> Directive:
    """nginx configuration as a tree of directives (quotes and comments handled)."""
    tokens = re.findall(r"'(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\"|#[^\n]*|[{};]|[^\s{};]+", text)
    tokens = [t for t in tokens if not t.startswith("#")]
    pos = 0

    def unquote(t: str) -> str:
        return t[1:-1] if len(t) >= 2 and t[0] == t[-1] and t[0] in "'\"" else t

    def block() -> list[Directive]:
        nonlocal pos
        items: list[Directive] = []
        while pos < len(tokens):
            tok = tokens[pos]
            if tok == "}":
                pos += 1
                return items
            words: list[str] = []
            while tokens[pos] not in ("{", ";", "}"):
                words.append(unquote(tokens[pos]))
                pos += 1
            end = tokens[pos]
            pos += 1
            assert end != "}", f"directive {words} not terminated by ';'"
            items.append(Directive(words[0], words[1:], block() if end == "{" else None))
        return items

    return Directive("main", [], block())


def nginx_size(text: str) -> int:
    """An nginx size ("64m", "16k", "1g", "512") in bytes."""
    m = re.fullmatch(r"(\d+)([kKmMgG]?)", text)
    assert m, f"not an nginx size: {text!r}"
    return int(m.group(1)) * 1024 ** " kmg".index((m.group(2) or " ").lower())


def dockerignore_regex(pattern: str) -> re.Pattern[str]:
    """Regex of one .dockerignore pattern (Go filepath.Match plus ``**``, as in moby)."""
    out = ""
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**/", i):
            out += "(?:.*/)?"
            i += 3
            continue
        if pattern.startswith("**", i):
            out += ".*"
            i += 2
            continue
        if c == "*":
            out += "[^/]*"
        elif c == "?":
            out += "[^/]"
        elif c == "[":
            j = pattern.index("]", i)
            out += pattern[i : j + 1]
            i = j
        else:
            out += re.escape(c)
        i += 1
    return re.compile(out + r"\Z")


def dockerignore_excludes(patterns: list[str], path: str) -> bool:
    """Whether the build context leaves ``path`` out: the last matching pattern wins, and a
    pattern that matches a parent folder matches everything inside it."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: n + 1]) for n in range(len(parts))]
    excluded = False
    for pat in patterns:
        negate = pat.startswith("!")
        rx = dockerignore_regex(pat[1:] if negate else pat)
        if any(rx.match(p) for p in prefixes):
            excluded = not negate
    return excluded


def dockerignore_patterns() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    pats = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
    return [p.lstrip("/") if not p.startswith("!") else "!" + p[1:].lstrip("/") for p in pats]


def load_entrypoint() -> ModuleType:
    spec = importlib.util.spec_from_file_location("lidarseg_entrypoint", ENTRYPOINT)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dockerfile() -> list[Instruction]:
    return parse_dockerfile(DOCKERFILE.read_text())


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(data, dict)
    return data


@pytest.fixture(scope="module")
def nginx() -> Directive:
    return parse_nginx(NGINX_CONF.read_text())


# ------------------------------------------------------------------------ local servers
@dataclass
class Recorder:
    """What the fake upstream saw, and how it should answer."""

    status: dict[str, int] = field(default_factory=dict)  # path -> status (default 200)
    requests: list[dict[str, Any]] = field(default_factory=list)
    sockets: list[socket.socket] = field(default_factory=list)


def start_server(rec: Recorder) -> tuple[ThreadingHTTPServer, int]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive, like uvicorn

        def setup(self) -> None:
            super().setup()
            rec.sockets.append(self.connection)

        def _answer(self) -> None:
            n = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(n) if n else b""
            path = self.path.split("?")[0]
            rec.requests.append(
                {
                    "path": path,
                    "n": len(body),
                    "headers": dict(self.headers.items()),
                    "peer": self.client_address,
                }
            )
            code = rec.status.get(path, 200)
            payload = b'{"error": "not ready"}' if code != 200 else b'{"ok": true}'
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(payload)))
            self.send_header("X-Sensor-Profile", "ouster-os1-64")
            self.send_header("X-Profile-Version", "3")
            self.send_header("X-Intensity-Scale", "65535")
            self.send_header("X-Request-ID", "set-by-the-replica")
            self.end_headers()
            self.wfile.write(payload)

        do_GET = _answer
        do_POST = _answer

        def log_message(self, format: str, *args: Any) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, server.server_address[1]


def stop_server(server: ThreadingHTTPServer, rec: Recorder) -> None:
    server.shutdown()
    server.server_close()
    for s in rec.sockets:  # also the kept-alive connections, as a dying replica would
        with contextlib.suppress(OSError):
            s.shutdown(socket.SHUT_RDWR)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def run_probe(cmd: list[str], port: int) -> int:
    """Run a HEALTHCHECK-style exec command with its 127.0.0.1:8000 pointed at ``port``."""
    argv = [a.replace("127.0.0.1:8000", f"127.0.0.1:{port}") for a in cmd]
    assert argv[0] == "python", argv
    return subprocess.run([sys.executable, *argv[1:]], capture_output=True, timeout=20).returncode


# ------------------------------------------------------------------------------ Dockerfile
def test_dockerfile_installs_exactly_the_makefile_system_libs(
    dockerfile: list[Instruction],
) -> None:
    runs = [i for i in final_stage(dockerfile) if i.keyword == "RUN" and "apt-get" in i.args]
    assert len(runs) == 1, "the runtime stage should install system packages in one RUN"
    run = runs[0].args
    image, make = sorted(apt_packages(run)), sorted(makefile_system_libs())
    assert image == make, f"the Dockerfile installs {image}, Makefile SYSTEM_LIBS is {make}"
    assert "--no-install-recommends" in run
    assert "apt-get update" in run and "rm -rf /var/lib/apt/lists/*" in run


def test_dockerfile_base_is_python_311_slim_bookworm(dockerfile: list[Instruction]) -> None:
    bases = [i.args.split()[0] for i in dockerfile if i.keyword == "FROM"]
    assert bases, "no FROM"
    for base in bases:
        assert base.startswith("python:3.11-slim") and "bookworm" in base, base


def test_dockerfile_installs_the_package_not_editable(dockerfile: list[Instruction]) -> None:
    installs = [i.args for i in dockerfile if i.keyword == "RUN" and "pip install" in i.args]
    assert any(re.search(r"pip install (--no-deps )?(--build-constraint \S+ )?\.(\s|$)", a)
               for a in installs), installs
    for a in installs:
        assert not re.search(r"pip install[^&]*\s(-e|--editable)\s", a), a
        assert "[test]" not in a, a
    # The admin endpoints refit models in the image: the fit extra's libraries must be there.
    assert any("'.[fit]'" in a or '".[fit]"' in a for a in installs), installs
    copies = " ".join(i.args for i in dockerfile if i.keyword == "COPY")
    for src in ("pyproject.toml", "setup.py", "README.md", "app/"):
        assert src in copies, src


def test_dockerfile_runtime_is_non_root_and_serves_the_baked_store(
    dockerfile: list[Instruction],
) -> None:
    final = final_stage(dockerfile)
    users = [i.args for i in final if i.keyword == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0"), users
    uid = users[-1].split(":")[0]
    assert uid == "10001"
    store_copies = [
        i for i in final if i.keyword == "COPY" and i.args.split()[-1].rstrip("/") == STORE_PATH
    ]
    assert len(store_copies) == 1, "model_store/ must be copied to the store path"
    assert "model_store" in store_copies[0].args and f"--chown={uid}:" in store_copies[0].args
    env = " ".join(i.args for i in final if i.keyword == "ENV")
    assert f"LIDARSEG_STORE={STORE_PATH}" in env
    volumes = [i for i in final if i.keyword == "VOLUME"]
    assert len(volumes) == 1 and json.loads(volumes[0].args) == [STORE_PATH]
    # Changes to a VOLUME path after its declaration are discarded by the builder.
    assert final.index(volumes[0]) > final.index(store_copies[0])
    assert [i.args for i in final if i.keyword == "EXPOSE"] == [str(SERVICE_PORT)]
    cmd = [json.loads(i.args) for i in final if i.keyword == "CMD"]
    assert cmd == [
        [
            "lidarseg",
            "serve",
            "--host",
            "0.0.0.0",
            "--port",
            str(SERVICE_PORT),
            "--store",
            STORE_PATH,
        ]
    ]
    entry = [json.loads(i.args) for i in final if i.keyword == "ENTRYPOINT"]
    assert entry and entry[0][-1].endswith("entrypoint.py")
    copied = " ".join(i.args for i in final if i.keyword == "COPY")
    assert "deploy/entrypoint.py" in copied and entry[0][-1] in copied


def dockerfile_healthcheck(instrs: list[Instruction]) -> list[str]:
    checks = [i.args for i in final_stage(instrs) if i.keyword == "HEALTHCHECK"]
    assert len(checks) == 1
    _opts, sep, cmd = checks[0].partition("CMD ")
    assert sep, checks[0]
    argv = json.loads(cmd)
    assert isinstance(argv, list)
    return [str(a) for a in argv]


def test_dockerfile_healthcheck_probes_healthz_and_fails_on_errors(
    dockerfile: list[Instruction],
) -> None:
    argv = dockerfile_healthcheck(dockerfile)
    assert "http://127.0.0.1:8000/healthz" in argv[-1]
    rec = Recorder()
    server, port = start_server(rec)
    try:
        assert run_probe(argv, port) == 0
        rec.status["/healthz"] = 500
        assert run_probe(argv, port) != 0
    finally:
        stop_server(server, rec)
    assert run_probe(argv, port) != 0  # nothing listening
    assert [r["path"] for r in rec.requests] == ["/healthz", "/healthz"]


# --------------------------------------------------------------------------- .dockerignore
def test_dockerignore_matcher_follows_docker_semantics() -> None:
    pats = ["**/__pycache__", "build", "*.md", "!README.md", "bench/results*.json"]
    assert dockerignore_excludes(pats, "app/x/__pycache__/y.pyc")
    assert dockerignore_excludes(pats, "__pycache__/y.pyc")
    assert dockerignore_excludes(pats, "build/lib/app.py")
    assert not dockerignore_excludes(pats, "app/build.py")
    assert not dockerignore_excludes(pats, "app/build/x.py")  # no ** : top level only
    assert dockerignore_excludes(pats, "NOTES.md")
    assert not dockerignore_excludes(pats, "README.md")
    assert not dockerignore_excludes(pats, "docs/x.md")  # * does not cross folders
    assert dockerignore_excludes(pats, "bench/results.json")
    assert not dockerignore_excludes(pats, "bench/run.py")


def test_dockerignore_keeps_every_copy_source_and_drops_local_clutter(
    dockerfile: list[Instruction],
) -> None:
    pats = dockerignore_patterns()
    sources: list[str] = []
    for i in dockerfile:
        if i.keyword != "COPY" or "--from=" in i.args:
            continue
        words = [w for w in i.args.split() if not w.startswith("--")]
        sources += [w.rstrip("/") for w in words[:-1]]
    assert {"pyproject.toml", "setup.py", "README.md", "app", "model_store",
            "deploy/entrypoint.py"} <= set(
        sources
    )
    for src in sources:
        assert (ROOT / src).exists(), f"the image build needs {src}, which is missing"
        assert not dockerignore_excludes(pats, src), f".dockerignore drops {src}"
        assert not dockerignore_excludes(pats, f"{src}/x.py") or not (ROOT / src).is_dir()
    for clutter in (
        ".venv/bin/python",
        ".git/HEAD",
        ".env",
        "app/__pycache__/scan.cpython-311.pyc",
        "app/pipeline/kernels/normals.cpython-311-x86_64-linux-gnu.so",
        "app/pipeline/kernels/normals.c",
        "app/formats/x.pyc",
        "lidarseg.egg-info/PKG-INFO",
        ".pytest_cache/v/x",
        ".mypy_cache/3.11/x.json",
        ".ruff_cache/x",
        ".hypothesis/examples/x",
        "tests/test_x.py",
        "bench/results.json",
        "bench/results-2026.json",
        "model_store/ouster-os1-64/.lock",
        "model_store/ouster-os1-64/.tmp-3f2a/profile.json",
        "artifacts/report.html",
        "dist/x.whl",
    ):
        assert dockerignore_excludes(pats, clutter), f".dockerignore lets {clutter} in"


# ------------------------------------------------------------------------ docker-compose.yml
def test_compose_replicates_the_service_without_fixed_names_or_host_ports(
    compose: dict[str, Any],
) -> None:
    services = compose["services"]
    assert set(services) >= {SERVICE, "proxy"}
    svc = services[SERVICE]
    assert svc["build"]["context"] == "." and svc["build"]["dockerfile"] == "Dockerfile"
    assert int(svc["deploy"]["replicas"]) >= 2
    assert "container_name" not in svc
    assert "ports" not in svc, "replicas must not publish host ports (they would collide)"
    assert str(SERVICE_PORT) in [str(p) for p in svc.get("expose", [])]


def test_compose_shares_one_named_volume_at_the_store_path(
    compose: dict[str, Any], dockerfile: list[Instruction]
) -> None:
    svc = compose["services"][SERVICE]
    mounts = [str(v).split(":") for v in svc["volumes"]]
    store_mounts = [m for m in mounts if m[1] == STORE_PATH]
    assert len(store_mounts) == 1
    name = store_mounts[0][0]
    assert not name.startswith((".", "/")), "a named volume, not a bind mount"
    assert name in compose["volumes"]
    assert svc["environment"]["LIDARSEG_STORE"] == STORE_PATH
    volume_decl = [json.loads(i.args) for i in final_stage(dockerfile) if i.keyword == "VOLUME"]
    assert volume_decl == [[STORE_PATH]]


def test_compose_passes_the_admin_token_from_the_host(compose: dict[str, Any]) -> None:
    env = compose["services"][SERVICE]["environment"]
    assert env["LIDARSEG_ADMIN_TOKEN"] == "${LIDARSEG_ADMIN_TOKEN:-}"


def test_compose_healthchecks_probe_readiness_and_fail_when_not_ready(
    compose: dict[str, Any],
) -> None:
    hc = compose["services"][SERVICE]["healthcheck"]
    argv = [str(a) for a in hc["test"]]
    assert argv[0] == "CMD" and "http://127.0.0.1:8000/readyz" in argv[-1]
    rec = Recorder()
    server, port = start_server(rec)
    try:
        assert run_probe(argv[1:], port) == 0
        rec.status["/readyz"] = 503
        assert run_probe(argv[1:], port) != 0
    finally:
        stop_server(server, rec)
    assert [r["path"] for r in rec.requests] == ["/readyz", "/readyz"]
    proxy_hc = compose["services"]["proxy"]["healthcheck"]["test"]
    assert proxy_hc[0] in ("CMD", "CMD-SHELL")


def test_compose_proxy_publishes_the_port_and_waits_for_healthy_replicas(
    compose: dict[str, Any], nginx: Directive
) -> None:
    proxy = compose["services"]["proxy"]
    image = str(proxy["image"])
    assert image.startswith(("nginx:", "traefik:"))
    if image.startswith("nginx:"):
        # deploy/nginx.conf uses `server ... resolve`, open source only since nginx 1.27.3.
        m = re.match(r"nginx:(\d+)\.(\d+)(?:\.(\d+))?", image)
        assert m, f"pin an nginx version: {image}"
        version = tuple(int(x or 0) for x in m.groups())
        assert version >= (1, 27, 3), image
    published, target = str(proxy["ports"][0]).rsplit(":", 1)
    assert published == str(SERVICE_PORT)
    listens = [d.args[0] for d in nginx.one("http").one("server").find("listen")]
    assert listens == [target]
    assert proxy["depends_on"][SERVICE]["condition"] == "service_healthy"
    mounts = [str(v) for v in proxy["volumes"]]
    assert "./deploy/nginx.conf:/etc/nginx/nginx.conf:ro" in mounts
    # The proxy's own health URL exists in the config it runs.
    url = compose["services"]["proxy"]["healthcheck"]["test"][-1]
    path = "/" + url.split("://", 1)[1].split("/", 1)[1]
    server = nginx.one("http").one("server")
    assert any(d.args == ["=", path] for d in server.find("location")), path


# ------------------------------------------------------------------------------ nginx.conf
def test_nginx_body_limit_equals_the_service_default(nginx: Directive) -> None:
    default = Settings.model_fields["max_body_bytes"].default
    limit = nginx.one("http").one("client_max_body_size").args[0]
    assert nginx_size(limit) == default
    assert not any(d.name == "client_max_body_size" for d in nginx.one("http").one("server").walk())


def test_nginx_balances_over_the_compose_service(nginx: Directive) -> None:
    http = nginx.one("http")
    upstreams = http.find("upstream")
    assert len(upstreams) == 1
    up = upstreams[0]
    servers = up.find("server")
    assert [s.args[0] for s in servers] == [f"{SERVICE}:{SERVICE_PORT}"]
    # Re-resolution of the replicas' addresses: `resolve` needs a resolver and a zone.
    assert "resolve" in servers[0].args
    assert up.find("zone")
    assert http.one("resolver").args[0] == "127.0.0.11"
    passes = [d for d in http.walk() if d.name == "proxy_pass"]
    assert passes and all(d.args == [f"http://{up.args[0]}"] for d in passes)


def test_nginx_keeps_connections_alive_without_racing_uvicorn(nginx: Directive) -> None:
    import uvicorn

    http = nginx.one("http")
    server = http.one("server")
    up = http.one("upstream")
    assert int(up.one("keepalive").args[0]) > 0
    assert server.one("proxy_http_version").args == ["1.1"]
    conn = [d.args for d in server.find("proxy_set_header") if d.args[0] == "Connection"]
    assert conn == [["Connection", ""]]
    uvicorn_idle = inspect.signature(uvicorn.Config).parameters["timeout_keep_alive"].default
    idle = up.one("keepalive_timeout").args[0]
    assert int(idle.rstrip("s")) < uvicorn_idle


def test_nginx_buffers_requests_and_passes_the_profile_headers(nginx: Directive) -> None:
    http = nginx.one("http")
    for d in http.walk():
        if d.name == "proxy_request_buffering":
            assert d.args == ["on"], "nginx must buffer uploads (slow clients)"
        if d.name == "proxy_hide_header":
            assert d.args[0].lower() not in (
                "x-sensor-profile",
                "x-profile-version",
                "x-intensity-scale",
            )
    server = http.one("server")
    headers = {d.args[0]: d.args[1] for d in server.find("proxy_set_header")}
    assert headers["X-Request-ID"].startswith("$")


def _patched_conf(tmp: Path, upstream_port: int, listen_port: int) -> Path:
    text = NGINX_CONF.read_text()
    replacements = {
        f"server {SERVICE}:{SERVICE_PORT} resolve": f"server 127.0.0.1:{upstream_port}",
        "listen 80;": f"listen 127.0.0.1:{listen_port};",
        "pid /var/run/nginx.pid;": f"pid {tmp}/nginx.pid;",
        # One worker, so both test requests share its upstream keep-alive cache.
        "worker_processes auto;": "worker_processes 1;",
    }
    for old, new in replacements.items():
        assert old in text, old
        text = text.replace(old, new)
    temp = "".join(
        f"    {kind}_temp_path {tmp}/{kind};\n"
        for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    text = text.replace("http {\n", "http {\n" + temp, 1)
    conf = tmp / "nginx.conf"
    conf.write_text(text)
    return conf


@pytest.mark.skipif(shutil.which("nginx") is None, reason="nginx is not installed here")
def test_nginx_proxies_for_real(tmp_path: Path) -> None:
    """deploy/nginx.conf on a local nginx with a fake replica (only the upstream address, the
    listen port and file paths are changed: `resolve` needs nginx >= 1.27.3 and Docker's DNS)."""
    rec = Recorder()
    upstream, up_port = start_server(rec)
    port = free_port()
    conf = _patched_conf(tmp_path, up_port, port)
    base = ["nginx", "-e", "stderr", "-p", str(tmp_path), "-c", str(conf)]
    glob = "daemon off;" + (" user root;" if os.geteuid() == 0 else "")
    check = subprocess.run([*base, "-g", glob, "-t"], capture_output=True, text=True, timeout=20)
    assert check.returncode == 0, check.stderr
    proc = subprocess.Popen([*base, "-g", glob], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline, "nginx did not start"
                time.sleep(0.05)

        def call(
            method: str, path: str, body: bytes | None = None, headers: dict[str, str] | None = None
        ) -> tuple[http.client.HTTPResponse, bytes]:
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
            c.request(method, path, body=body, headers=headers or {})
            r = c.getresponse()
            data = r.read()
            c.close()
            return r, data

        scan = os.urandom(2 * 1024 * 1024)  # one OS1-64 scan's size
        r, _ = call("POST", "/segment?sensor=ouster-os1-64", scan, {"X-Request-ID": "rid-1"})
        assert r.status == 200
        seen = rec.requests[-1]
        assert seen["n"] == len(scan) and seen["headers"]["X-Request-ID"] == "rid-1"
        assert seen["headers"]["X-Forwarded-For"] == "127.0.0.1"
        assert "Connection" not in seen["headers"]  # keep-alive towards the replica
        assert r.headers.get_all("X-Request-ID") == ["rid-1"]
        assert r.headers["X-Sensor-Profile"] == "ouster-os1-64"
        assert r.headers["X-Profile-Version"] == "3"
        assert r.headers["X-Intensity-Scale"] == "65535"

        r, _ = call("GET", "/profiles")
        rid = rec.requests[-1]["headers"]["X-Request-ID"]
        assert re.fullmatch(r"[0-9a-f]{32}", rid) and r.headers.get_all("X-Request-ID") == [rid]
        assert rec.requests[-1]["peer"] == rec.requests[-2]["peer"], "connection not reused"

        rec.status["/readyz"] = 503  # the replica's own error answer passes through untouched
        r, data = call("GET", "/readyz")
        assert r.status == 503 and data == b'{"error": "not ready"}'

        limit = Settings.model_fields["max_body_bytes"].default
        r, _ = call("POST", "/segment", b"\0" * limit)
        assert r.status == 200 and rec.requests[-1]["n"] == limit
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
        c.putrequest("POST", "/segment")
        c.putheader("Content-Length", str(limit + 1))
        c.endheaders()
        r = c.getresponse()
        assert r.status == 413 and r.headers["Content-Type"] == "application/json"
        assert "64 MiB" in json.loads(r.read())["error"]
        c.close()

        count = len(rec.requests)
        stop_server(upstream, rec)
        r, data = call("GET", "/profiles")
        assert r.status == 502 and "error" in json.loads(data)
        assert len(rec.requests) == count
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        stop_server(upstream, rec)


# --------------------------------------------------------------------------- entrypoint
def _make_store(root: Path, profiles: dict[str, int]) -> ModelStore:
    """A real store with ``profiles`` (name -> number of versions, the last one active)."""
    store = ModelStore(root)
    for name, n in profiles.items():
        for v in range(1, n + 1):
            store.publish(name, {"profile.json": f'{{"v": {v}}}'.encode()}, activate=v == n)
    return store


def _tree(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def test_entrypoint_seeds_an_empty_store_with_whole_profiles(tmp_path: Path) -> None:
    ep = load_entrypoint()
    seed = tmp_path / "seed"
    _make_store(seed, {"ouster-os1-64": 2, "velodyne-vlp32c": 1})
    store = tmp_path / "store"
    store.mkdir()
    (store / ".tmp-seed-ouster-os1-64-dead").mkdir()  # left by a seeder that died
    assert ep.seed_store(store, seed) == ["ouster-os1-64", "velodyne-vlp32c"]
    assert _tree(store) == _tree(seed)
    assert ModelStore(store).active_version("ouster-os1-64") == 2
    assert not list(store.glob(".tmp-seed-*"))
    ModelStore(store).verify("ouster-os1-64", 1)  # checksums intact


def test_entrypoint_never_touches_a_store_that_has_profiles(tmp_path: Path) -> None:
    ep = load_entrypoint()
    seed = tmp_path / "seed"
    _make_store(seed, {"ouster-os1-64": 1, "velodyne-vlp32c": 1})
    store = tmp_path / "store"
    _make_store(store, {"ouster-os1-64": 3})
    before = _tree(store)
    assert ep.seed_store(store, seed) == []
    assert _tree(store) == before
    assert ep.seed_store(tmp_path / "nowhere", tmp_path / "no-seed") == []
    assert not (tmp_path / "nowhere").exists()


def test_entrypoint_creates_a_missing_store(tmp_path: Path) -> None:
    ep = load_entrypoint()
    seed = tmp_path / "seed"
    _make_store(seed, {"ouster-os1-64": 1})
    store = tmp_path / "deep" / "store"
    assert ep.seed_store(store, seed) == ["ouster-os1-64"]
    assert ModelStore(store).profiles() == ["ouster-os1-64"]


def test_entrypoint_finds_the_store_the_command_serves() -> None:
    ep = load_entrypoint()
    env = {"LIDARSEG_STORE": "/env/store"}
    assert ep.store_from_command(["lidarseg", "serve", "--store", "/a"], env) == Path("/a")
    assert ep.store_from_command(["lidarseg", "serve", "--store=/b"], env) == Path("/b")
    assert ep.store_from_command(["lidarseg", "serve"], env) == Path("/env/store")
    assert ep.store_from_command(["lidarseg", "serve"], {}) == Path(STORE_PATH)


def _run_entrypoint(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    full = {**os.environ, "PYTHONPATH": str(ROOT), **env}
    return subprocess.run(
        [sys.executable, str(ENTRYPOINT), *args],
        env=full,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_entrypoint_replicas_starting_together_seed_once(tmp_path: Path) -> None:
    seed = tmp_path / "seed"
    _make_store(seed, {"ouster-os1-64": 2, "velodyne-vlp32c": 2})
    store = tmp_path / "store"
    store.mkdir()
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "LIDARSEG_STORE": str(store),
        "LIDARSEG_SEED_FROM": str(seed),
    }
    procs = [
        subprocess.Popen(
            [sys.executable, str(ENTRYPOINT), "true"], env=env, stderr=subprocess.PIPE, text=True
        )
        for _ in range(4)
    ]
    errs = [p.communicate(timeout=60)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0, 0], errs
    assert sum("seeded" in e for e in errs) == 1, errs
    assert _tree(store) == _tree(seed)


def test_entrypoint_execs_the_command_and_drops_an_empty_token(tmp_path: Path) -> None:
    show = "import os; print(repr(os.environ.get('LIDARSEG_ADMIN_TOKEN')))"
    off = {"LIDARSEG_SEED_STORE": "0"}
    res = _run_entrypoint([sys.executable, "-c", show], {**off, "LIDARSEG_ADMIN_TOKEN": ""})
    assert (res.returncode, res.stdout.strip()) == (0, "None")
    res = _run_entrypoint([sys.executable, "-c", show], {**off, "LIDARSEG_ADMIN_TOKEN": "s3"})
    assert res.stdout.strip() == "'s3'"
    res = _run_entrypoint(["sh", "-c", "exit 7"], off)
    assert res.returncode == 7  # the command's own status: the entrypoint was replaced
    assert _run_entrypoint([], off).returncode == 2
    # Seeding disabled: an empty store stays empty.
    empty = tmp_path / "empty"
    empty.mkdir()
    seed = tmp_path / "seed"
    _make_store(seed, {"ouster-os1-64": 1})
    res = _run_entrypoint(["true", "--store", str(empty)], {**off, "LIDARSEG_SEED_FROM": str(seed)})
    assert res.returncode == 0 and not any(empty.iterdir())


def test_entrypoint_fails_clearly_when_the_store_cannot_be_written(tmp_path: Path) -> None:
    seed = tmp_path / "seed"
    _make_store(seed, {"ouster-os1-64": 1})
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    res = _run_entrypoint(
        ["true"], {"LIDARSEG_STORE": str(blocker / "store"), "LIDARSEG_SEED_FROM": str(seed)}
    )
    assert res.returncode == 1
    assert "cannot seed the empty model store" in res.stderr
    assert "Traceback" not in res.stderr


# ------------------------------------------------------------------ docker compose config
def _compose_cli() -> list[str] | None:
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if probe.returncode == 0:
            return ["docker", "compose"]
    return None


@pytest.mark.skipif(_compose_cli() is None, reason="the docker compose v2 plugin is not installed")
def test_docker_compose_config_accepts_the_file() -> None:
    cli = _compose_cli()
    assert cli is not None
    env = {**os.environ, "LIDARSEG_ADMIN_TOKEN": "s3cret"}
    res = subprocess.run(
        [*cli, "-f", str(COMPOSE), "config", "--format", "json"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr
    cfg = json.loads(res.stdout)
    svc = cfg["services"][SERVICE]
    assert svc["deploy"]["replicas"] >= 2
    assert svc["environment"]["LIDARSEG_ADMIN_TOKEN"] == "s3cret"
    assert any(v["target"] == STORE_PATH and v["type"] == "volume" for v in svc["volumes"])


@pytest.mark.skipif(
    shutil.which("docker-compose") is None, reason="legacy docker-compose (v1) is not installed"
)
def test_legacy_docker_compose_config_accepts_the_file() -> None:
    env = {**os.environ, "LIDARSEG_ADMIN_TOKEN": "s3cret"}
    res = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "config"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr
    cfg = yaml.safe_load(res.stdout)
    assert cfg["services"][SERVICE]["environment"]["LIDARSEG_ADMIN_TOKEN"] == "s3cret"
    assert cfg["services"][SERVICE]["deploy"]["replicas"] >= 2
