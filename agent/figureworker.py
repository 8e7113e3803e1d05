"""`cpf simulate`'s figure worker: the five figures drawn on the machine's other core(s) while
the command flies, writes its logs and its summary, and finished before the command returns.

`Painter(mission, out)` forks the worker at once (before the command imports the flight's
modules); it imports matplotlib while the command flies. `draw(logs)` sends it the logs (from
a thread: the worker reads them once matplotlib is imported); `drawn()` waits for the names of
what it drew or why it could not; `close()` ends it (at once if its answer was not awaited).
Once it has the logs the worker forks a helper (matplotlib already imported, the logs already
received: copy-on-write, a few ms) that draws HELPER_FIGURES on the other core while the worker
draws the rest, and waits for it: the drawing's wall time is about half its CPU time (with one
core to run on, or no process to fork, the worker draws all five). A command killed outright
is the worker's EOF; the worker's SIGTERM ends its helper. Every
figure is the same image, byte for byte, whichever process draws it (`agent.figures`).
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

from protocol.mission import Mission


class Painter:
    """The figure worker: a forked process that imports matplotlib at once, then
    draws the logs it is sent (`draw`) and answers the names of what it drew, or why it could
    not (`drawn`). `close` waits for it to exit (10 s at most), or ends it at once when its
    answer was not awaited: it never outlives the command."""

    def __init__(self, mission: Mission, out: Path) -> None:
        import importlib.util
        import multiprocessing

        if importlib.util.find_spec("matplotlib") is None:  # said before the flight, not after
            raise ModuleNotFoundError("No module named 'matplotlib'", name="matplotlib")

        ctx = multiprocessing.get_context("fork")
        self.pipe, theirs = ctx.Pipe()
        self.proc = ctx.Process(target=_paint, args=(theirs, self.pipe, mission, out),
                                name="cpf-figures")  # fmt: skip
        self.proc.start()
        theirs.close()
        self.answered = False
        self.sender: Any = None  # the thread sending the logs (`draw`)
        self.unsent: str | None = None  # why that thread could not send them

    def draw(self, logs) -> None:
        """Send the logs from a thread: the worker reads them only once matplotlib is
        imported, and this process writes the logs and the summary meanwhile."""
        import threading

        def send() -> None:
            try:
                self.pipe.send(logs)
            except OSError:  # the worker is gone; `drawn` says why
                pass
            except BaseException as exc:  # noqa: BLE001 - `drawn` says it, the worker is ended
                self.unsent = f"the logs could not be sent to it: {type(exc).__name__}: {exc}"

        self.sender = threading.Thread(target=send, name="cpf-figures-send", daemon=True)
        self.sender.start()

    def drawn(self) -> list[str] | str:
        if self.sender is not None:
            self.sender.join()
        if self.unsent is not None:  # the worker waits for logs that will not come
            return self.unsent
        try:
            answer = self.pipe.recv()
        except EOFError:  # it died (killed, or out of memory): its exit code says how
            self.proc.join(5.0)
            answer = f"the figure worker exited (code {self.proc.exitcode})"
        self.answered = True
        return answer

    def close(self) -> None:
        """A worker whose answer was not awaited (the command failed or was interrupted) is
        ended at once: a failed run wants no figures, and Ctrl-C should not wait for them."""
        if not self.answered:
            self.proc.terminate()
        if self.sender is not None:  # a send the worker no longer reads fails at once
            self.sender.join(10.0)
        self.pipe.close()
        self.proc.join(10.0)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join()


def _paint(conn, commands, mission: Mission, out: Path) -> None:
    """The figure worker's body: matplotlib first, then the logs, then what it drew. At the
    command's own priority: niced, it was starved on a busy machine (six test workers on two
    cores) and the command then waited 20-25 s for figures that take 0.6 s of CPU. The
    command's end of the pipe (inherited by the fork) is closed first, so that a command
    killed outright (SIGKILL, or SIGTERM, which it does not catch) is this one's EOF."""
    commands.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the command's: it ends the worker
    try:
        from agent.figures import prepare

        prepare()
        logs = conn.recv()
        conn.send(_draw_on_two_cores(conn, mission, logs, out))
    except EOFError:  # the command ended first (it failed): nothing to draw, no one to tell
        pass
    except Exception as exc:  # whatever stops the drawing is the command's error message
        try:
            conn.send(f"{type(exc).__name__}: {exc}")
        except OSError:
            pass
    finally:
        conn.close()


# The figures the worker's helper draws (about half the drawing's CPU; the worker the rest).
HELPER_FIGURES = ("coordination_error", "gamma_dot", "path_following_error")


def _draw_on_two_cores(conn, mission: Mission, logs, out: Path) -> list[str] | str:
    """The five figures' names, or why they could not be drawn: the worker draws some while
    a helper forked from it (matplotlib already imported, the logs already received) draws
    HELPER_FIGURES on the other core; the worker waits for it. The worker's SIGTERM (`close`
    of a worker whose answer was not awaited) ends the helper too."""
    from agent.figures import FIGURES, draw_figures

    if cores() < 2:  # one core to draw on: the worker draws all five
        return [p.name for p in draw_figures(mission, logs, out)]
    read_fd, write_fd = os.pipe()
    # SIGTERM is held from before the fork until each side has its own handling: a `close`
    # landing in between would otherwise end the worker and leave the helper drawing.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        pid = os.fork()
    except OSError:  # no process to be had (EAGAIN, ENOMEM): the worker draws all five
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
        os.close(read_fd)
        os.close(write_fd)
        return [p.name for p in draw_figures(mission, logs, out)]
    if pid == 0:  # the helper: "ok" and its names, or its error, on the pipe; never returns
        try:
            conn.close()  # the command's pipe is the worker's alone: its EOF is the worker's
            os.close(read_fd)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
            try:
                names = [p.name for p in draw_figures(mission, logs, out, HELPER_FIGURES)]
                text = "\n".join(["ok", *names])
            except Exception as exc:
                text = f"{type(exc).__name__}: {exc}"
            os.write(write_fd, text.encode())
        finally:
            os._exit(0)
    os.close(write_fd)

    def end_helper(signum, frame):
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):  # already reaped
            pass
        os._exit(128 + signum)

    signal.signal(signal.SIGTERM, end_helper)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    try:
        mine = [p.name for p in draw_figures(
            mission, logs, out, tuple(n for n in FIGURES if n not in HELPER_FIGURES))]  # fmt: skip
    except BaseException:
        os.kill(pid, signal.SIGKILL)
        raise
    finally:
        with os.fdopen(read_fd, "rb") as pipe:
            said = pipe.read().decode()
        _, status = os.waitpid(pid, 0)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if status or not said:
        return f"the figure helper exited (code {os.waitstatus_to_exitcode(status)})"
    first, *theirs = said.split("\n")
    if first != "ok":
        return said  # the helper's error
    order = {f"{n}.png": k for k, n in enumerate(FIGURES)}
    return sorted([*mine, *theirs], key=lambda n: order.get(n, len(order)))


def cores() -> int:
    """The cores this process may run on (its affinity: taskset, a container's cpuset)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)
