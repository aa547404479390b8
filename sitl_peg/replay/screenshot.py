"""Headless screenshots of a recording, for checking the layout on a machine with no display.

Needs a Vulkan driver; on a headless Linux box the software one (``apt-get install mesa-vulkan-drivers
libvulkan1``, lavapipe) is enough. :func:`vulkan_available` says whether one is installed, so tests can skip with
the reason.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any

from sitl_peg.replay.layout import TIMELINE


def vulkan_available() -> bool:
    """True if a Vulkan ICD (driver manifest) is installed."""
    return bool(
        glob.glob("/usr/share/vulkan/icd.d/*.json")
        or glob.glob("/etc/vulkan/icd.d/*.json")
    )


def rerun_executable() -> str:
    """The rerun viewer binary shipped with rerun-sdk (run directly, so stopping it stops the viewer itself)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    if exe.is_file():
        return str(exe)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError(
            "no rerun viewer executable found (rerun-sdk's rerun_cli/rerun or 'rerun' on PATH)"
        )
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def screenshot(
    rrd_path: str | Path,
    png_path: str | Path,
    *,
    at_s: float | None = None,
    settle_s: float = 6.0,
) -> list[str]:
    """Open ``rrd_path`` in a headless viewer, pause at sim time ``at_s`` and save ``png_path``.

    Returns the text of every view report (errors/warnings the views show; empty when all views draw)."""
    import rerun as rr

    # rerun-sdk 0.47 has the viewer client as rerun.Viewer (rerun.experimental.ViewerClient warns there)
    if hasattr(rr, "Viewer"):
        ViewerClient: Any = rr.Viewer
    else:
        from rerun.experimental import ViewerClient

    previous = os.environ.get("RUST_LOG")
    os.environ["RUST_LOG"] = (
        previous or "warn"
    )  # the viewer inherits it: no INFO chatter on our stderr
    try:
        viewer = ViewerClient.spawn(
            headless=True,
            port=_free_port(),
            hide_welcome_screen=True,
            executable_path=rerun_executable(),
        )
    finally:
        if previous is None:
            del os.environ["RUST_LOG"]
    try:
        viewer.open(str(Path(rrd_path).resolve()))
        time.sleep(
            settle_s
        )  # let the viewer ingest the file before moving the time cursor
        if at_s is not None:
            viewer.set_time(TIMELINE, duration=float(at_s), play_state="paused")
            time.sleep(2.0)
        viewer.save_screenshot(str(Path(png_path).resolve()))
        reports: list[str] = []
        for view in viewer.get_state().views:
            for r in getattr(view, "reports", None) or []:
                reports.append(f"{getattr(view, 'name', '?')}: {r}")
        return reports
    finally:
        viewer.quit()
