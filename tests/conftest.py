"""Shared fixtures.  Tests run in float32 by default; x64 tests enter
``jax.enable_x64(True)`` themselves.

``pytest --rss-report=PATH`` (or ``TPSN_JAX_RSS_REPORT=PATH``) records each test
file's peak resident memory in the process that ran it (each xdist worker runs
whole files with ``--dist loadfile``) and writes them to ``PATH`` as JSON, largest
first; the terminal summary lists the largest ten.  ``peak_mb`` is the file's own
peak (Linux: the high-water mark is reset when a file starts), ``start_mb`` and
``end_mb`` what the process held before and after it (what earlier files left
behind: compiled programs in jax's caches), ``children_peak_mb`` the largest
subprocess it waited for, where that grew during the file.  Until the run ends,
``PATH.partial.jsonl`` gets one line per finished file (what is left of a killed run).

After each test file, jax's compiled programs are dropped (``jax.clear_caches``)
and freed memory handed back to the system: a worker's memory is then bounded by
its largest file, not by the sum of every file it ran (``--keep-jax-caches`` keeps
them, to measure the difference).
"""

import json
import os
import platform
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def uniform_cloud(rng, n, d, size=0.3, offset=0.5):
    """A metre-scale cloud away from the origin (like a robot's table scene)."""
    pts = rng.uniform(0.0, size, size=(n, d))
    pts[:, 0] += offset
    return pts


# ---- per-file peak memory (--rss-report) -------------------------------------------------------

def pytest_addoption(parser):
    parser.addoption("--rss-report", default=os.environ.get("TPSN_JAX_RSS_REPORT") or None,
                     metavar="PATH",
                     help="write each test file's peak resident memory (MB) to PATH as JSON")
    parser.addoption("--keep-jax-caches", action="store_true",
                     help="keep jax's compiled programs from one test file to the next")


def _release_memory():
    """Drops jax's compiled programs and returns freed heap memory to the system."""
    import gc

    jax = sys.modules.get("jax")
    if jax is not None:
        jax.clear_caches()
    gc.collect()
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except (OSError, AttributeError):  # not glibc
            pass


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item, nextitem):
    yield  # the file's module fixtures are torn down by now when nextitem is in another file
    if nextitem is None or nextitem.path != item.path:
        if not item.config.getoption("--keep-jax-caches"):
            _release_memory()


def _status_kb(field):
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``, ``VmHWM``), or None off Linux."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _lifetime_peak_kb(who):
    import resource

    peak = resource.getrusage(who).ru_maxrss
    return peak // 1024 if sys.platform == "darwin" else peak  # macOS reports bytes


def _reset_peak():
    """Resets the process's high-water mark (Linux >= 4.0); False where it cannot."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class _RssRecorder:
    def __init__(self, worker, partial):
        import resource

        self.worker = worker
        self.partial = partial  # one JSON line per finished file, kept if the run is killed
        self.children = resource.RUSAGE_CHILDREN
        self.records = []
        self.current = None

    def start(self, path):
        self.finish()
        exact = _reset_peak()
        rss = _status_kb("VmRSS")
        self.current = dict(file=path, worker=self.worker, tests=0, t0=time.monotonic(),
                            start_kb=rss if rss is not None else 0,
                            children0=_lifetime_peak_kb(self.children), exact=exact)

    def finish(self):
        cur, self.current = self.current, None
        if cur is None:
            return
        import resource

        peak = _status_kb("VmHWM") if cur["exact"] else None
        if peak is None:
            peak = _lifetime_peak_kb(resource.RUSAGE_SELF)
        end = _status_kb("VmRSS")
        children = _lifetime_peak_kb(self.children)
        self.records.append(dict(
            file=cur["file"], worker=cur["worker"], tests=cur["tests"],
            seconds=round(time.monotonic() - cur["t0"], 1),
            peak_mb=round(peak / 1024, 1), start_mb=round(cur["start_kb"] / 1024, 1),
            end_mb=round((end if end is not None else 0) / 1024, 1),
            children_peak_mb=round(children / 1024, 1) if children > cur["children0"] else None,
            peak_is="this file" if cur["exact"] else "process lifetime"))
        try:
            with open(self.partial, "a") as f:  # one short line: a single append
                f.write(json.dumps(self.records[-1]) + "\n")
        except OSError:
            pass


class _XdistController:
    """Collects each finished worker's records (registered only where xdist runs)."""

    def __init__(self, config):
        self.config = config

    def pytest_testnodedown(self, node, error):
        records = getattr(node, "workeroutput", {}).get("tpsn_rss")
        if records:
            self.config._tpsn_rss_all.extend(records)


def pytest_configure(config):
    if config.getoption("--rss-report"):
        worker = getattr(config, "workerinput", {}).get("workerid", "main")
        partial = config.getoption("--rss-report") + ".partial.jsonl"
        if not hasattr(config, "workerinput") and os.path.exists(partial):
            os.remove(partial)  # an earlier run's
        os.makedirs(os.path.dirname(os.path.abspath(partial)), exist_ok=True)
        config._tpsn_rss = _RssRecorder(worker, partial)
        config._tpsn_rss_all = []
        if config.pluginmanager.hasplugin("xdist") and not hasattr(config, "workerinput"):
            config.pluginmanager.register(_XdistController(config), "tpsn_rss_controller")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    rec = getattr(item.config, "_tpsn_rss", None)
    if rec is not None:
        path = item.nodeid.split("::")[0]
        if rec.current is None or rec.current["file"] != path:
            rec.start(path)
        rec.current["tests"] += 1
    yield


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    config = session.config
    rec = getattr(config, "_tpsn_rss", None)
    if rec is None:
        return
    rec.finish()
    if hasattr(config, "workeroutput"):  # an xdist worker: the controller writes the report
        config.workeroutput["tpsn_rss"] = rec.records
        return
    records = sorted(config._tpsn_rss_all + rec.records, key=lambda r: -r["peak_mb"])
    config._tpsn_rss_records = records
    import importlib.metadata

    try:
        jax_version = importlib.metadata.version("jax")
    except importlib.metadata.PackageNotFoundError:
        jax_version = None
    report = dict(python=platform.python_version(), jax=jax_version,
                  machine=f"{platform.machine()}, {os.cpu_count()} cores",
                  load_average=list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                  workers=len({r["worker"] for r in records}), files=records)
    path = config.getoption("--rss-report")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(report, f, indent=1)
    os.replace(tmp, path)
    if os.path.exists(rec.partial):
        os.remove(rec.partial)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    records = getattr(config, "_tpsn_rss_records", None)
    if not records:
        return
    tr = terminalreporter
    tr.write_sep("-", f"peak resident memory per test file (MB; report: "
                      f"{config.getoption('--rss-report')})")
    tr.write_line(f"{'peak':>8} {'start':>8} {'end':>8} {'child':>7} {'s':>6}  worker  file")
    for r in records[:10]:
        child = "" if r["children_peak_mb"] is None else f"{r['children_peak_mb']:.0f}"
        tr.write_line(f"{r['peak_mb']:8.0f} {r['start_mb']:8.0f} {r['end_mb']:8.0f} {child:>7} "
                      f"{r['seconds']:6.1f}  {r['worker']:<6}  {r['file']}")
