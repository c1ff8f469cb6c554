"""What the benchmarks under scripts/ share: argument lists, CSV and PNG output (atomic),
and the peak-memory probes of a worker process (Linux /proc)."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

from btftorch.io import atomic_write

#: Where the real captures are (rti/ITEM, diligent/OBJECT): $BTFTORCH_DATA, else ./data.
DATA = Path(os.environ.get("BTFTORCH_DATA", "data"))


def names(text: str) -> list[str]:
    """A comma-separated list of names."""
    return [x.strip() for x in text.split(",") if x.strip()]


def ints(text: str) -> list[int]:
    return [int(x) for x in names(text)]


def floats(text: str) -> list[float]:
    return [float(x) for x in names(text)]


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_write(path) as tmp:
        Path(tmp).write_bytes(data)


def _cell(v):
    if not isinstance(v, float):
        return v
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.6g}"


def write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    """rows as CSV with the columns `fields` (missing keys empty, floats to 6 digits)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: _cell(r.get(k, "")) for k in fields})
    write_bytes(path, buf.getvalue().encode())


def save_png(fig, path: Path, *, dpi: int = 110) -> None:
    """Write a matplotlib figure as PNG and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    write_bytes(path, buf.getvalue())


def status_kib(key: str) -> int | None:
    """A memory figure of this process from /proc/self/status (VmRSS, VmHWM), or None."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def reset_peak_rss() -> bool:
    """Reset the VmHWM peak of this process (Linux >= 4.0); False where not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False
