"""Zenoh's own log, read back into the command that runs the session.

Zenoh refuses a TLS link with a reason (unknown CA, no client certificate, expired, name
mismatch) but only says so in its Rust log; `zenoh.open` raises a bare "Unable to connect", and
a listener (the router) reports nothing at all unless that log is on. The installed
eclipse-zenoh (1.10) offers one way to turn it on, `zenoh.init_log_from_env_or(level)`, which
writes formatted lines to the process's file descriptor 1; it has no hook into Python's
`logging`. So `install` points fd 1 at a pipe and a reader thread sorts what comes out of it:
lines in Zenoh's log format are parsed (level, target, message, without the Rust source
locations) and handed to the command's sink (stderr for `cpf router` and `cpf mission`, the
event log for `cpf agent`); every other line (the command's own prints, a child process) goes
on to the real stdout unchanged and in order. At exit the pipe is drained and fd 1 restored.

The level is `warn` unless `RUST_LOG` says otherwise (`RUST_LOG=zenoh=debug`); TLS refusals
are logged at `warn` on both sides, except a peer's (to the configured endpoints at `debug`, to
peers it learnt of at `trace`), which are kept from those levels too. `NO_COLOR` is set so
the lines carry no ANSI escapes. Installed once per process and only when stdout is the
process's real stdout (not inside a test's capture); `installed()` is None otherwise and the
commands work as before, without reasons.
"""

from __future__ import annotations

import atexit
import os
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

# "2026-12-15T12:51:35.222170Z  WARN acc-0 ThreadId(06) zenoh_link_tls::unicast: text"
_LINE = re.compile(
    r"^\S+Z\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?:\S+\s+)?ThreadId\(\d+\)\s+"
    r"(?P<target>[\w:]+):\s(?P<text>.*)$"
)
_SOURCE = re.compile(r"\s+at /\S+\.rs:\d+\.?")  # Rust source locations
_NOISE = (" Hint: increase the system open file limit.",)  # zenoh adds it to every accept error

_MARK = b"\x00cpf-zenoh-log-sync "
# Warnings every peer logs at start-up that say nothing to act on (the links are checked by
# `agent.runtime.tls.refused_at_start`); kept when RUST_LOG is set.
_QUIET = ("Scouting delay elapsed before start conditions are met.",)
Sink = Callable[["LogLine"], None]


@dataclass(frozen=True)
class LogLine:
    level: str  # TRACE, DEBUG, INFO, WARN, ERROR
    target: str  # the Rust module, e.g. zenoh_link_tls::unicast
    text: str


def clean(text: str) -> str:
    """Zenoh's message without Rust source locations and misleading hints."""
    text = _SOURCE.sub("", text).strip()
    for noise in _NOISE:
        text = text.replace(noise.strip(), "").strip()
    return text


def parse(line: str) -> LogLine | None:
    """A Zenoh log line as (level, target, text), None if `line` is not one."""
    m = _LINE.match(line.rstrip("\n"))
    if m is None:
        return None
    return LogLine(m["level"], m["target"], clean(m["text"]))


# What rustls' reasons mean for a cpf user, and what to fix (first match wins).
_HINTS = (
    ("peer sent no certificates", "a client connected without a certificate (mutual TLS)"),
    (
        "CertificateRequired",
        "the other side requires our certificate: give --tls-certificate and --tls-private-key",
    ),
    ("UnknownIssuer", "the other side's certificate is not signed by our root CA"),
    ("UnknownCA", "the other side does not trust the CA that signed our certificate"),
    ("CertificateExpired", "the other side says our certificate has expired"),
    ("Expired", "the other side's certificate has expired (or a clock is wrong)"),
    ("NotValidYet", "a certificate is not valid yet (is a clock wrong?)"),
    (
        "NotValidForName",
        "the other side's certificate does not name the host connected to: it needs a SAN for "
        "it (an IP SAN when reached by address)",
    ),
    (
        "not valid for name",
        "the other side's certificate does not name the host connected to: it needs a SAN for "
        "it (an IP SAN when reached by address)",
    ),
    ("BadSignature", "the certificate's signature does not match the CA of that name"),
    ("DecryptError", "the other side found our certificate's signature wrong (another CA?)"),
    ("InvalidContentType", "a client spoke plain TCP, not TLS, to this tls/ listener"),
    ("BadCertificate", "the other side refused our certificate"),
    ("invalid peer certificate", "the other side's certificate was refused"),
    ("fatal alert", "the other side refused the TLS handshake"),
)


def tls_reason(text: str) -> str | None:
    """`text` with what it means, if it is a TLS refusal; None otherwise."""
    for needle, meaning in _HINTS:
        if needle in text:
            return f"{text} ({meaning})"
    return None


class ZenohLog:
    """The reader of Zenoh's log: keeps the recent lines, and passes each to the sink."""

    def __init__(self, read_fd: int, stdout_fd: int, sink: Sink, write_fd: int = 1) -> None:
        self._read_fd = read_fd
        self._write_fd = write_fd  # the pipe's write end as the process sees it (fd 1)
        self._stdout_fd = stdout_fd
        self._sink = sink
        self._lock = threading.Lock()
        self.recent: deque[LogLine] = deque(maxlen=200)
        self._marks = 0
        self.verbose = "RUST_LOG" in os.environ  # the user chose the levels: keep every line
        self._seen_mark = 0
        self._thread = threading.Thread(target=self._pump, name="zenoh-log", daemon=True)
        self._thread.start()

    def set_sink(self, sink: Sink) -> None:
        with self._lock:
            self._sink = sink

    def sync(self, timeout_s: float = 1.0) -> None:
        """Wait until every line written to fd 1 before this call has been read."""
        if not self._thread.is_alive():
            return  # fd 1 is the real stdout again: nothing to wait for, no marker to write
        with self._lock:
            self._marks += 1
            mark = self._marks
        os.write(self._write_fd, _MARK + str(mark).encode() + b"\n")
        deadline = time.monotonic() + timeout_s
        while self._seen_mark < mark and time.monotonic() < deadline:
            time.sleep(0.005)

    def tls_refusals(self) -> list[str]:
        """The TLS refusals logged so far, with what they mean, oldest first."""
        self.sync()
        with self._lock:
            lines = list(self.recent)
        return [r for r in (tls_reason(x.text) for x in lines) if r]

    def _pump(self) -> None:
        """Read the pipe until it closes. Whatever happens, fd 1 ends up on the real stdout
        again, so a print can never block on a pipe nobody reads (an agent must never stall
        on its log)."""
        try:
            with open(self._read_fd, "rb", buffering=0) as pipe:
                pending = b""
                while chunk := pipe.read(65536):
                    pending += chunk
                    *lines, pending = pending.split(b"\n")
                    for raw in lines:
                        self._one(raw + b"\n")
                if pending:
                    self._one(pending)
        except Exception:  # noqa: BLE001 - see the docstring
            pass
        finally:
            if self._write_fd == 1:
                try:
                    os.dup2(self._stdout_fd, 1)
                except OSError:
                    pass

    def _one(self, raw: bytes) -> None:
        try:
            self._sort(raw)
        except Exception:  # noqa: BLE001 - one odd line must not end the reader
            pass

    def _sort(self, raw: bytes) -> None:
        if raw.startswith(_MARK):
            self._seen_mark = int(raw[len(_MARK) :])
            return
        line = parse(raw.decode("utf-8", "replace"))
        if line is not None and not self.verbose:
            if line.level in ("INFO", "DEBUG", "TRACE") and not line.text.startswith(
                "Unable to connect"
            ):
                return  # below warn only the orchestrator's refusals are wanted (see install)
            if line.text in _QUIET:
                return
        if line is None:
            try:
                os.write(self._stdout_fd, raw)
            except OSError:  # the reader of our stdout went away; keep draining Zenoh's
                pass
            return
        with self._lock:
            self.recent.append(line)
            sink = self._sink
        try:
            sink(line)
        except Exception:  # noqa: BLE001 - a failing sink must not stop the log
            pass

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


_INSTALLED: ZenohLog | None = None


def stderr_sink(prefix: str) -> Sink:
    """Each line to the `cpf.zenoh` logger, on the terminal as `<prefix>: zenoh WARN <target>:
    <text>` (a TLS refusal with what it means; stderr from WARN, `agent.logs`)."""
    from agent import logs

    log = logs.get("zenoh")
    extra = {"prog": prefix}

    def sink(line: LogLine) -> None:
        text = tls_reason(line.text) or line.text
        message = f"zenoh {line.level} {line.target}: {text}"
        log.log(logs.level_of(line.level), message, extra=extra)

    return sink


def install(sink: Sink, level: str = "warn") -> ZenohLog | None:
    """Turn Zenoh's log on and route it to `sink` (once per process; later calls only swap
    the sink). None when stdout is not the process's own (a test capture): nothing changes."""
    global _INSTALLED
    if _INSTALLED is not None:
        _INSTALLED.set_sink(sink)
        return _INSTALLED
    if sys.stdout is not sys.__stdout__ or sys.stdout is None:
        return None
    try:
        if sys.stdout.fileno() != 1:
            return None
    except (OSError, ValueError, AttributeError):
        return None
    import zenoh

    sys.stdout.flush()
    os.environ.setdefault("NO_COLOR", "1")
    read_fd, write_fd = os.pipe()
    stdout_fd = os.dup(1)
    os.dup2(write_fd, 1)
    os.close(write_fd)
    _INSTALLED = ZenohLog(read_fd, stdout_fd, sink)

    def restore() -> None:
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        os.dup2(stdout_fd, 1)  # closes the pipe's last write end held by this process
        _INSTALLED.join(1.0)

    atexit.register(restore)
    # A peer's refused links are logged below warn only: "Unable to connect to configured peer
    # ...! <reason>. Retry in 1s." at debug, "Unable to connect to newly scouted peer ... on
    # tls/...: <reason>" at trace. So the orchestrator is read at trace and the reader drops
    # its other lines below warn.
    zenoh.init_log_from_env_or(f"{level},zenoh::net::runtime::orchestrator=trace")
    return _INSTALLED


def installed() -> ZenohLog | None:
    return _INSTALLED
