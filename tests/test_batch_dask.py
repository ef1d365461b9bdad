"""The batch on a real local Dask cluster: a ``dask scheduler`` process and two ``dask worker`` processes on
loopback (free ports chosen by the OS, read back from the scheduler file), torn down at the end. Its summary must
equal the local process pool's, apart from the columns that describe the run (timings, which process ran it)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from quadflow.batch import RUN_COLUMNS, BatchSettings, run_batch
from quadflow.errors import QuadflowError

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "logs"
REAL_LOG = REPO.parent / "shared" / "logs" / "fleet" / "31-3-2015_83.BIN"
LSQ = BatchSettings(methods=("lsq",), figures=False)
THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")}


def _stop(procs: list[subprocess.Popen], grace: float = 15.0) -> None:
    """SIGTERM each process group, wait up to ``grace`` seconds, then SIGKILL what is left."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=10)


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    pytest.importorskip("distributed")
    from distributed import Client

    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    env = {**os.environ, **THREAD_ENV, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "dask"]
    logs = []

    def start(args: list[str], name: str) -> subprocess.Popen:
        fh = open(d / f"{name}.log", "wb")  # noqa: SIM115 - closed at teardown
        logs.append(fh)
        return subprocess.Popen(cmd + args, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=d,
                                start_new_session=True)

    procs: list[subprocess.Popen] = []
    workers: list[subprocess.Popen] = []
    try:
        procs.append(start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                            "--scheduler-file", str(sched_file)], "scheduler"))
        deadline = time.monotonic() + 120
        address = None
        while time.monotonic() < deadline and address is None:
            if procs[0].poll() is not None:
                pytest.fail(f"dask scheduler exited: {(d / 'scheduler.log').read_text()[-2000:]}")
            try:
                address = json.loads(sched_file.read_text())["address"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.3)
        assert address and address.startswith("tcp://127.0.0.1:"), "the scheduler did not start"
        for i in (1, 2):
            workers.append(start(["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
                                  "--no-dashboard", "--name", f"w{i}", "--local-directory", str(d / f"w{i}")],
                                 f"worker{i}"))
        with Client(address, timeout=60, set_as_default=False) as c:
            c.wait_for_workers(2, timeout=120)
        yield address
    finally:
        _stop(workers)  # workers first, while the scheduler can still see them leave
        _stop(procs)
        for fh in logs:
            fh.close()
    assert all(p.poll() is not None for p in procs + workers)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dask_logs") / "logs"
    (root / "sub").mkdir(parents=True)
    shutil.copy(SAMPLES / "sample_ardupilot.tlog", root / "a.tlog")
    shutil.copy(SAMPLES / "sample_px4.ulg", root / "sub" / "a.tlog.ulg")
    if REAL_LOG.is_file():
        shutil.copy(REAL_LOG, root / "sub" / "real flight.BIN")
    (root / "broken.bin").write_bytes(b"\xa3\x95" + b"\x00" * 3000)
    return root


def _comparable(df: pd.DataFrame) -> pd.DataFrame:
    drop = [c for c in df.columns if c in RUN_COLUMNS or c.endswith(".time_s")]
    return df.drop(columns=drop)


def test_dask_cluster_summary_equals_process_pool(dask_cluster, folder, tmp_path):
    pool = run_batch(folder, tmp_path / "pool", settings=LSQ, workers=2)
    dask = run_batch(folder, tmp_path / "dask", settings=LSQ, scheduler=dask_cluster)
    a = pd.read_csv(pool.summary_csv, keep_default_na=False, na_values=[""])
    b = pd.read_csv(dask.summary_csv, keep_default_na=False, na_values=[""])
    assert len(a) == len(b) >= 3 + (2 if REAL_LOG.is_file() else 0)
    assert list(a.columns) == list(b.columns)
    a, b = _comparable(a), _comparable(b)
    num = [c for c in a.columns if pd.api.types.is_numeric_dtype(a[c]) and pd.api.types.is_numeric_dtype(b[c])]
    other = [c for c in a.columns if c not in num]
    assert num and other
    pd.testing.assert_frame_equal(a[other].astype(str), b[other].astype(str))
    np.testing.assert_allclose(a[num].to_numpy(float), b[num].to_numpy(float), rtol=1e-9, atol=0, equal_nan=True)
    assert set(a.outcome) >= {"ok", "error"}
    # the Dask workers did the work, one thread each, in processes other than this one
    assert dask.rows and all(not r["worker"].endswith(f":{os.getpid()}") for r in dask.rows)
    assert {r["threads"] for r in dask.rows} == {"1"}
    # the per-mission reports are the same files
    for r in pool.rows:
        if r.get("report"):
            ja = json.loads((pool.out_dir / r["report"] / "report.json").read_text())["parameters"]
            jb = json.loads((dask.out_dir / r["report"] / "report.json").read_text())["parameters"]
            assert ja == jb
    # resuming on the cluster skips the done logs
    again = run_batch(folder, tmp_path / "dask", settings=LSQ, scheduler=dask_cluster)
    assert again.n_resumed == sum(1 for r in dask.rows if r["outcome"] != "error")


def test_unreachable_scheduler_is_a_clear_error(folder, tmp_path):
    pytest.importorskip("distributed")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free now, nobody listening
    t0 = time.monotonic()
    with pytest.raises(QuadflowError, match="cannot connect to the Dask scheduler"):
        run_batch(folder, tmp_path / "out", settings=LSQ, scheduler=f"tcp://127.0.0.1:{port}", connect_timeout=3)
    assert time.monotonic() - t0 < 60
    assert not (tmp_path / "out").exists()  # checked before the output folder is touched
