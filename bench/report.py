"""What every benchmark records next to its numbers: the machine and versions, and the JSON file in bench/out/.

A benchmark calls :func:`print_machine` before it measures and :func:`write_json` at the end, so every result
file says which CPU, GPU, memory and library versions produced it (numbers from different machines do not
compare).
"""

from __future__ import annotations

import json
import os
import platform
from importlib import metadata
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out"
_PACKAGES = {
    "numpy": "numpy",
    "torch": "torch",
    "pybullet": "pybullet",
    "zenoh": "eclipse-zenoh",
    "rerun": "rerun-sdk",
}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ram_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine() -> dict:
    """Host, CPU model, cores, RAM (GiB), load, GPU (when torch sees one) and library versions."""
    info = {
        "host": platform.node(),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "ram_gb": _ram_gb(),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        **{name: _version(dist) for name, dist in _PACKAGES.items()},
    }
    import torch

    info["torch_threads"] = torch.get_num_threads()
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info


def machine_line(info: dict | None = None) -> str:
    """One printable line of :func:`machine`."""
    m = info or machine()
    gpu = f", GPU {m['gpu']}" if "gpu" in m else ", no GPU"
    return (
        f"machine: {m['cpu']}, {m['cores']} cores, {m['ram_gb']} GiB{gpu}; python {m['python']}, "
        f"torch {m['torch']}, pybullet {m['pybullet']}, zenoh {m['zenoh']}; load {m['load_avg']}"
    )


def print_machine() -> dict:
    """Print :func:`machine_line` and return the machine record for :func:`write_json`."""
    info = machine()
    print(machine_line(info), flush=True)
    return info


def write_json(path: str | Path, payload: dict, info: dict | None = None) -> Path:
    """Write ``payload`` with the machine record under ``"machine"`` as indented JSON; a bare file name goes
    to bench/out/. Returns the path written (and prints it)."""
    path = Path(path)
    if path.parent == Path("."):
        path = OUT / path
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"machine": info or machine(), **payload}, indent=2))
    print(f"wrote {path}", flush=True)
    return path
