"""The launcher's supervisor: prefixed logs, restart with backoff, clean stop; and its plan."""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path

from services.launcher.cli import UpSettings, plan
from services.launcher.supervisor import Spec, Supervisor
from tests.helpers import wait_for

CRASHER = [sys.executable, "-c", "import time; print('up', flush=True); time.sleep(0.2); raise SystemExit(3)"]
SLEEPER = [sys.executable, "-c", "import time; print('sleeping', flush=True); time.sleep(60)"]
STUBBORN = [sys.executable, "-c",
            "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); "
            "time.sleep(60)"]


def test_crashed_child_is_restarted_with_growing_backoff_and_logs_are_prefixed() -> None:
    out = io.StringIO()
    sup = Supervisor([Spec("crasher", CRASHER), Spec("sleeper", SLEEPER)], out=out, color=False,
                     backoff_min=0.1, backoff_max=0.4)
    sup.start()
    try:
        def restarted_twice() -> bool:
            sup.poll()
            return sup.child("crasher").restarts >= 2
        wait_for(restarted_twice, 15, "two restarts")
        assert sup.child("sleeper").restarts == 0
    finally:
        sup.stop(timeout=2)
    text = out.getvalue()
    assert "crasher | up" in text and "sleeper | sleeping" in text
    assert "exited with code 3" in text and "restarting in 0.1s" in text and "restarting in 0.2s" in text
    assert all(c.proc is not None and c.proc.poll() is not None for c in sup.children)


def test_stop_kills_children_that_ignore_sigterm() -> None:
    out = io.StringIO()
    sup = Supervisor([Spec("stubborn", STUBBORN)], out=out, color=False)
    sup.start()
    wait_for(lambda: "ready" in out.getvalue(), 10, "child ready")
    t0 = time.monotonic()
    sup.stop(timeout=0.5)
    assert time.monotonic() - t0 < 5
    assert "killed" in out.getvalue()
    assert "stopped" in sup.table()


def test_one_shot_child_is_not_restarted() -> None:
    out = io.StringIO()
    sup = Supervisor([Spec("job", CRASHER, restart=False)], out=out, color=False)
    sup.start()

    def exited() -> bool:
        sup.poll()
        return sup.child("job").state == "exited"
    wait_for(exited, 10, "job exit")
    sup.stop()
    assert sup.child("job").restarts == 0


def test_plan_puts_routers_first_and_wires_endpoints(tmp_path: Path) -> None:
    s = UpSettings.build({"robot_port": 17001, "server_port": 17002, "state_dir": tmp_path})
    specs = plan("all", s, None)
    names = [sp.name for sp in specs]
    assert names[0] == "server-router" and "robot-router" in names
    assert names.index("robot-router") < names.index("lidar")
    robot_router = next(sp for sp in specs if sp.name == "robot-router")
    assert "tcp/127.0.0.1:17002" in robot_router.argv  # robot router → server router
    lidar = next(sp for sp in specs if sp.name == "lidar")
    assert "tcp/127.0.0.1:17001" in lidar.argv
    center = next(sp for sp in specs if sp.name == "center")
    assert str(tmp_path / "center.sqlite") in center.argv
    assert [sp.name for sp in plan("server", s, None)] == ["server-router", "center", "dashboard"]
    dashboard = next(sp for sp in specs if sp.name == "dashboard")
    assert "tcp/127.0.0.1:17002" in dashboard.argv and "8080" in dashboard.argv
    assert "dashboard" not in {sp.name for sp in plan("all", s.model_copy(update={"dashboard": False}),
                                                    None)}
    no_replay = UpSettings.build({"source": None})
    assert {"camera", "lidar3d", "lidar2d", "odom"} <= {sp.name for sp in plan("robot", no_replay, None)}


def test_children_stop_when_the_launcher_is_killed(tmp_path) -> None:
    """kill -9 of the launcher must not leave its services running unsupervised."""
    import os
    import signal
    import subprocess

    script = tmp_path / "launch.py"
    script.write_text(
        "import sys, time\n"
        "from services.launcher.supervisor import Spec, Supervisor\n"
        f"sup = Supervisor([Spec('sleeper', {SLEEPER!r})], color=False)\n"
        "sup.start()\n"
        "print(sup.pid('sleeper'), flush=True)\n"
        "time.sleep(60)\n")
    launcher = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    assert launcher.stdout is not None
    child = int(launcher.stdout.readline())
    # kill only once the child is up and quiet (a child writing to a dead pipe dies anyway)
    assert "sleeping" in launcher.stdout.readline()
    launcher.send_signal(signal.SIGKILL)
    launcher.wait(10)

    def gone() -> bool:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return True
        with open(f"/proc/{child}/stat") as f:
            return f.read().split()[2] == "Z"
    wait_for(gone, 10, "the child to stop with its launcher")
