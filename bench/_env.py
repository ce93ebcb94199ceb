"""Machine and version facts written at the top of every bench/results file."""
from __future__ import annotations

import os
import platform
import subprocess
from datetime import UTC, datetime


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_rev() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def machine_header() -> str:
    """A Markdown block: date, commit, CPU, cores, load, versions."""
    import numpy
    import scipy

    try:
        import open3d

        o3d = open3d.__version__
    except ImportError:
        o3d = "n/a"
    import batloc

    la = os.getloadavg()
    return (f"- date: {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, batloc {batloc.__version__} ({git_rev()})\n"
            f"- machine: {cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}\n"
            f"- versions: numpy {numpy.__version__}, scipy {scipy.__version__}, open3d {o3d}\n"
            f"- load average at start: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} (other jobs share the cores when > 0)\n")


def md_table(header: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"
