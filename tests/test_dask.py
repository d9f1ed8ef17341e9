"""The studies on Dask: a cluster reached by its address gives the serial results, a worker's bug
propagates, a bad address is one line, and an interrupted study resumes to the full result."""

from __future__ import annotations

import json
import socket
import types

import pytest

from mami_drake.cli import main
from mami_drake.studies.runner import Journal, map_runs
from mami_drake.studies.workers import RecycleWorker

MC = ["montecarlo", "--runs", "4", "--duration", "0.3", "--seed", "5"]


def _without_wall_time(summary: dict) -> dict:
    """The Monte Carlo summary less the one measured field (the call's wall time)."""
    return {k: v for k, v in summary.items() if k != "wall_time_s"}


def test_cli_faults_on_a_cluster_equal_the_serial_ones(dask_cluster, tmp_path, monkeypatch, capsys):
    import mami_drake.studies.faults as faults

    monkeypatch.setattr(faults, "FAULTS", {k: faults.FAULTS[k] for k in
                                           ("none (+20 % payload)", "macro torque limit 122 N m")})
    monkeypatch.setattr(faults, "CONTROLLERS", {"adaptive": faults.CONTROLLERS["adaptive"]})
    common = ["faults", "--duration", "0.3"]
    assert main(common + ["--processes", "1", "--out", str(tmp_path / "serial")]) == 0
    assert main(common + ["--scheduler", dask_cluster.scheduler_address, "--out", str(tmp_path / "dask")]) == 0
    serial = json.loads((tmp_path / "serial" / "faults.json").read_text())
    assert len(serial) == 2 and all(d["survived"] for d in serial)
    assert (tmp_path / "dask" / "faults.json").read_text() == (tmp_path / "serial" / "faults.json").read_text()
    # every cell was journaled as it finished: the header, then one line per cell
    lines = (tmp_path / "dask" / "faults.jsonl").read_text().splitlines()
    assert len(lines) == 3 and sorted(json.loads(x)["index"] for x in lines[1:]) == [0, 1]


def test_a_workers_bug_propagates_with_its_traceback(dask_cluster):
    from mami_drake.studies.tradeoff import tradeoff_row

    with pytest.raises(AttributeError, match="gains") as excinfo:
        map_runs(tradeoff_row, [None, None], scheduler=dask_cluster.scheduler_address)
    assert any(entry.name == "tradeoff_row" for entry in excinfo.traceback)  # the worker's frame


def test_an_unreachable_scheduler_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path):
    import mami_drake.studies.runner as runner

    monkeypatch.setattr(runner, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for address in (f"tcp://127.0.0.1:{port}", "not-an-address"):
        rc = main(MC + ["--scheduler", address, "--out", str(tmp_path / "mc")])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1, err
        assert err.startswith("mami-drake: error: cannot reach the Dask scheduler at") and address in err


@pytest.mark.slow
def test_an_interrupted_montecarlo_resumes_to_the_full_result(dask_cluster, tmp_path, capsys):
    full, part = tmp_path / "full", tmp_path / "part"
    assert main(MC + ["--processes", "1", "--out", str(full)]) == 0
    lines = (full / "montecarlo.jsonl").read_text().splitlines()
    assert len(lines) == 1 + 4 and json.loads(lines[0])["study"] == "montecarlo"
    by_index = {json.loads(x)["index"]: x for x in lines[1:]}
    # What a study killed after runs 2 and 0 leaves: their lines, and the next one cut short.
    part.mkdir()
    kept = [lines[0], by_index[2], by_index[0]]
    (part / "montecarlo.jsonl").write_text("\n".join(kept) + "\n" + by_index[1][:200])
    assert main(MC + ["--scheduler", dask_cluster.scheduler_address, "--resume", "--out", str(part)]) == 0
    resumed = json.loads((part / "montecarlo.json").read_text())
    assert _without_wall_time(resumed) == _without_wall_time(json.loads((full / "montecarlo.json").read_text()))
    after = (part / "montecarlo.jsonl").read_text().splitlines()
    assert after[:3] == kept  # the finished runs were kept, not run again
    assert sorted(json.loads(x)["index"] for x in after[3:]) == [1, 3]  # only the missing ones ran
    capsys.readouterr()
    # A resume of another study is refused in one line, before any run.
    rc = main(MC + ["--payload-range", "0.1", "--processes", "1", "--resume", "--out", str(part)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "cannot resume" in err and "(payload_range differ)" in err
    assert (part / "montecarlo.jsonl").read_text().splitlines() == after  # and the journal is untouched


def test_a_resumed_tradeoff_keeps_its_rows_and_refuses_other_parameters(tmp_path):
    from mami_drake.simulation import Scenario
    from mami_drake.studies.tradeoff import run_tradeoff

    base = Scenario(motion={"duration": 0.05})
    kw = dict(scales=(1e3, 1e4), time_steps=(1e-3,), payload_errors=(0.2,), processes=1, progress=False)
    path = tmp_path / "tradeoff.jsonl"
    full = run_tradeoff(base, journal=path, **kw)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n")  # the header and the first row
    marked = json.loads(lines[1])
    marked["result"]["peak_torque_norm"] = -1.0  # a stored row is used as stored
    path.write_text(lines[0] + "\n" + json.dumps(marked) + "\n")
    resumed = run_tradeoff(base, journal=path, resume=True, **kw)
    assert resumed[marked["index"]]["peak_torque_norm"] == -1.0
    other = 1 - marked["index"]
    assert {k: v for k, v in resumed[other].items() if k != "wall_time_s"} == {
        k: v for k, v in full[other].items() if k != "wall_time_s"}
    with pytest.raises(ValueError, match=r"cannot resume: .*\(scales differ\)"):
        run_tradeoff(base, journal=path, resume=True, **{**kw, "scales": (1e3, 2e4)})


def test_a_journal_of_another_kind_is_refused(tmp_path):
    path = tmp_path / "j.jsonl"
    with Journal(path, "faults", {"cells": [1]}) as j:
        j.record(0, {"a": 1})
    with pytest.raises(ValueError, match="a faults journal, not a montecarlo one"):
        Journal(path, "montecarlo", {"cells": [1]}, resume=True)
    path.write_text("hello\n")
    with pytest.raises(ValueError, match="not a study journal"):
        Journal(path, "faults", {"cells": [1]}, resume=True)
    # without resume an old file is replaced by a fresh journal
    assert Journal(path, "faults", {"cells": [2]}).done == {}


def test_the_recycling_plugin_retires_a_worker_past_its_limit():
    calls = []
    worker = types.SimpleNamespace(
        loop=types.SimpleNamespace(add_callback=lambda fn, **kw: calls.append((fn, kw))),
        close_gracefully=object(),
    )
    lenient, strict = RecycleWorker(rss_limit=1 << 50), RecycleWorker(rss_limit=1)
    for plugin in (lenient, strict):
        plugin.setup(worker)
        plugin.transition("k1", "ready", "executing")  # a task starting: no check
        plugin.transition("k1", "executing", "memory")
        plugin.transition("k2", "executing", "memory")
    assert len(calls) == 1  # the strict one, once: a closing worker is not closed again
    fn, kw = calls[0]
    assert fn is worker.close_gracefully and kw["restart"] is True and "RSS" in kw["reason"]


def test_the_embedded_cluster_listens_on_localhost_only():
    """The scheduler, the worker and every HTTP server of theirs (the dashboard, the workers page,
    the identity JSON) bind the loopback interface: nothing answers on the machine's address."""
    import ipaddress

    import psutil

    from mami_drake.studies.runner import local_cluster

    def listening(proc):
        return [c.laddr for c in proc.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]

    me = psutil.Process()
    before = set(listening(me))
    with local_cluster(1) as cluster:
        http_port = cluster.scheduler.http_server.port
        ours = [a for a in listening(me) if a not in before]
        for child in me.children(recursive=True):
            ours += listening(child)
        # the scheduler's HTTP server and at least the scheduler, the worker and its nanny
        assert http_port in {a.port for a in ours}, ours
        assert len(ours) >= 4, ours
        exposed = [a for a in ours if not ipaddress.ip_address(a.ip).is_loopback]
        assert not exposed, f"listening beyond loopback: {exposed}"


_TLS_CHECK = """
import sys
import dask
import pytest
from distributed import LocalCluster
from distributed.security import Security
from mami_drake.studies.runner import SchedulerUnreachable, engine, map_runs

key, cert = sys.argv[1], sys.argv[2]
config = {"distributed.comm.tls.ca-file": cert, "distributed.comm.require-encryption": True}
for role in ("client", "scheduler", "worker"):
    config[f"distributed.comm.tls.{role}.cert"] = cert
    config[f"distributed.comm.tls.{role}.key"] = key
with dask.config.set(config):
    security = Security()
with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tls", host="127.0.0.1",
                  security=security, dashboard_address="127.0.0.1:0") as cluster:
    address = cluster.scheduler_address
    assert address.startswith("tls://"), address
    with dask.config.set(config):
        assert map_runs(abs, [-1, -2, 3], scheduler=address) == [1, 2, 3]
    # the same address without the certificates: a TLS server that a plain client cannot use
    with pytest.raises(SchedulerUnreachable, match="cannot reach the Dask scheduler"), engine(scheduler=address):
        pass
print("tls ok")
"""


def test_a_tls_scheduler_is_reached_with_the_certificates_of_dasks_config(tmp_path):
    """docs/cluster.md's way to secure a shared cluster: TLS, the client's certificate in Dask's
    configuration; ``--scheduler tls://...`` connects with it, and without it is refused.

    Run in a fresh interpreter, as a user's ``--scheduler`` run is: in the test session's own
    process, after the earlier test files, the in-process TLS cluster stalled for minutes (twice,
    at this test, in whole-suite runs; alone it passes in 3 s); once, in a fresh interpreter
    too, the test took 235 s, and 1.4 s on the next run. Cause not found. The 600 s limit turns a
    hang into a failure and lets a stall of that kind pass."""
    import shutil
    import subprocess
    import sys

    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run([openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "1", "-subj", "/CN=localhost"], check=True, capture_output=True)
    out = subprocess.run([sys.executable, "-c", _TLS_CHECK, str(key), str(cert)], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0 and out.stdout.strip().endswith("tls ok"), out.stderr[-3000:]


def test_the_embedded_clusters_teardown_leaves_the_nannys_logging_as_it_was():
    """The teardown after the last result hides the nanny's warnings about killing a slow-exiting
    worker (harmless then), and only there: the logger's level is restored afterwards."""
    import logging

    from mami_drake.studies.runner import engine

    nanny = logging.getLogger("distributed.nanny")
    nanny.setLevel(logging.INFO)
    try:
        with engine(processes=2) as e:
            assert e.workers == 2
            assert nanny.level == logging.INFO  # while runs are on, its warnings are shown
        assert nanny.level == logging.INFO
    finally:
        nanny.setLevel(logging.NOTSET)
