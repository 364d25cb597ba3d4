"""`offboard tune` and offboard.tuning.sweep: determinism across backends, infeasible rows, CLI errors, plots."""

import csv
import io
import socket
import subprocess
import sys

import numpy as np
import pytest

from offboard import tuning
from offboard.cli import main
from offboard.control.design import TubeDesign
from offboard.control.scenario import load_scenario
from offboard.errors import ConfigError

K_SMALL = "0.3,0.2 0.7,0.6"
KF_SMALL = "0.9,0.8 0.8,0.6"


def small_spec(seed=0, runs=2, steps=30):
    sc = load_scenario(None)
    combs = tuning.grid(tuning.parse_pole_pairs(K_SMALL, "k"), tuning.parse_pole_pairs(KF_SMALL, "kf"), base=sc)
    return tuning.SweepSpec(sc, combs, runs=runs, steps=steps, seed=seed, axis="y")


@pytest.fixture(scope="module")
def serial():
    """The small sweep (2 K x 2 K_f, 2 runs) in this process: (result, csv text)."""
    res = tuning.run_sweep(small_spec(), workers=1)
    return res, tuning.csv_text(res.rows)


def parse(text):
    return list(csv.DictReader(io.StringIO(text)))


def test_serial_rows_are_complete(serial):
    res, text = serial
    rows = parse(text)
    assert list(rows[0].keys()) == list(tuning.COLUMNS)
    assert [r["combination"] for r in rows] == ["0", "1", "2", "3"]
    assert [(r["k_poles"], r["kf_poles"]) for r in rows] == [
        ("0.3,0.2", "0.9,0.8"), ("0.3,0.2", "0.8,0.6"), ("0.7,0.6", "0.9,0.8"), ("0.7,0.6", "0.8,0.6")]
    for r in rows:
        assert r["status"] == "ok", r["detail"]
        assert float(r["Z_area_y"]) > 0 and int(r["Z_vertices_y"]) >= 3
        assert float(r["modified_cost_mean"]) > 0 and float(r["tube_cost_mean"]) > 0
        assert int(r["modified_x_violations"]) == 0
    # the paper's trends (5.1, 5.2): faster K poles -> smaller Z; slower K_f poles -> larger X_f and X_N
    assert float(rows[0]["Z_area_y"]) < float(rows[2]["Z_area_y"])
    assert float(rows[0]["Xf_area_y"]) > float(rows[1]["Xf_area_y"])
    assert float(rows[0]["XN_area_y"]) > float(rows[1]["XN_area_y"])
    assert res.pareto and all(rows[i]["pareto_best"] == "1" for i in res.pareto)
    assert all("_time_" in c for c in tuning.TIMING_COLUMNS) and "design_time_s" in tuning.TIMING_COLUMNS
    assert "modified_settle_s_mean" not in tuning.TIMING_COLUMNS
    assert set(tuning.COLUMN_HELP) == set(tuning.COLUMNS)
    # K_f {0.8, 0.6}: x0 in X_N but not in X̄_N -> controller 1 starts from the x̄₀ of the modified problem
    # (x0 in x̄₀ ⊕ Z, TubeMPC.reset), so both controllers solve every step to optimality and stay in the tube
    assert rows[1]["x0_in_XN"] == "1" and rows[1]["x0_in_XN_bar"] == "0"
    assert int(rows[1]["tube_nonoptimal_steps"]) == 0 and int(rows[1]["modified_nonoptimal_steps"]) == 0
    assert int(rows[1]["tube_tube_exits"]) == 0
    assert rows[0]["x0_in_XN_bar"] == "1" and int(rows[0]["tube_nonoptimal_steps"]) == 0


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_two_local_workers_give_the_same_csv(serial):
    _, text = serial
    res2 = tuning.run_sweep(small_spec(), workers=2)
    text2 = tuning.csv_text(res2.rows)
    assert tuning.without_timing(text2) == tuning.without_timing(text)
    assert text2 != text  # the timing columns are there (and differ): the comparison above drops only them


def test_split_runs_give_the_same_rows(serial):
    """Runs of one combination split over several tasks (many workers, few combinations): same rows."""
    _, text = serial
    spec = small_spec()
    tasks = tuning.make_tasks(spec, parallelism=8)
    assert len(tasks) > len(spec.combinations)
    res = tuning.assemble(spec, [tuning.evaluate_task(t) for t in reversed(tasks)])
    assert tuning.without_timing(tuning.csv_text(res.rows)) == tuning.without_timing(text)


def test_another_seed_changes_the_closed_loop_but_not_the_sets(serial):
    _, text = serial
    spec = small_spec(seed=7)
    res = tuning.assemble(spec, [tuning.evaluate_task(t) for t in tuning.make_tasks(spec)])
    a, b = parse(text), parse(tuning.csv_text(res.rows))
    assert [r["Z_area_y"] for r in a] == [r["Z_area_y"] for r in b]
    assert [r["XN_area_y"] for r in a] == [r["XN_area_y"] for r in b]
    assert [r["modified_cost_mean"] for r in a] != [r["modified_cost_mean"] for r in b]


def test_run_seeds_come_from_seed_combination_and_run():
    s = {tuning.run_seed(0, c, r) for c in range(5) for r in range(5)}
    assert len(s) == 25
    assert tuning.run_seed(3, 1, 2) == tuning.run_seed(3, 1, 2) != tuning.run_seed(4, 1, 2)
    ss = np.random.SeedSequence(entropy=3, spawn_key=(1, 2))
    assert tuning.run_seed(3, 1, 2) == int(ss.generate_state(1, np.uint64)[0])


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_dask_cluster_gives_the_same_csv_as_local(serial):
    from distributed import LocalCluster

    _, text = serial
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        done = []
        res = tuning.run_sweep(small_spec(), scheduler=cluster.scheduler_address,
                               on_task_done=lambda d, t: done.append((d, t)))
    assert done and done[-1][0] == done[-1][1]
    assert tuning.without_timing(tuning.csv_text(res.rows)) == tuning.without_timing(text)


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_dask_worker_processes_give_the_same_csv_as_local(serial):
    """Two dask worker processes (tasks and results pickled over TCP on 127.0.0.1)."""
    from distributed import LocalCluster

    _, text = serial
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        res = tuning.run_sweep(small_spec(), scheduler=cluster.scheduler_address)
    assert tuning.without_timing(tuning.csv_text(res.rows)) == tuning.without_timing(text)


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_cli_scheduler_gives_the_same_csv_as_cli_local(tmp_path, capsys):
    from distributed import LocalCluster

    argv = ["tune", "--k-poles", "0.7,0.6", "--kf-poles", KF_SMALL, "--runs", "2", "--steps", "20", "--no-plots"]
    assert main([*argv, "--workers", "1", "--out", str(tmp_path / "local")]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert main([*argv, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "dask")]) == 0
    assert "dask scheduler tcp://127.0.0.1:" in capsys.readouterr().out
    a, b = ((tmp_path / d / "tuning.csv").read_text() for d in ("local", "dask"))
    assert tuning.without_timing(a) == tuning.without_timing(b)


@pytest.mark.timeout(30)
def test_unreachable_scheduler_is_a_config_error():
    from conftest import free_port

    port = free_port(socket.SOCK_STREAM)  # nothing listens there
    with pytest.raises(ConfigError, match="--scheduler: cannot connect"):
        tuning.run_sweep(small_spec(), scheduler=f"tcp://127.0.0.1:{port}", connect_timeout_s=1.0)


def test_sets_only_sweep_chooses_without_cost():
    sc = load_scenario(None)
    spec = tuning.SweepSpec(sc, tuning.grid([(0.7, 0.6)], [(0.9, 0.8), (0.8, 0.6)], base=sc), runs=0, steps=10)
    res = tuning.run_sweep(spec, workers=1)
    assert [r["status"] for r in res.rows] == ["ok", "ok"]
    assert all(r["modified_cost_mean"] is None and r["XN_area_y"] > 0 for r in res.rows)
    assert res.pareto == [0]  # same Z and |u_bar|; K_f {0.9, 0.8} has the larger X_N


def test_infeasible_combinations_are_rows_with_a_reason():
    sc = load_scenario(None)
    # K {0.05, 0.02}: KZ wider than U on the wall axis (U_bar empty); K {0.9, 0.8}: Z wider than X on z (p_z >= -0.2 m);
    # K {0.7, 0.6} with K_f {0.3, 0.2}: X_f so small that x0 = (0.5, 0, 0.5, 0, 0.5, 0) is outside X_N
    combs = tuning.grid([(0.05, 0.02), (0.9, 0.8), (0.7, 0.6)], [(0.3, 0.2)], base=sc)
    spec = tuning.SweepSpec(sc, combs, runs=1, steps=10, seed=0)
    res = tuning.run_sweep(spec, workers=1)
    rows = parse(tuning.csv_text(res.rows))
    assert [r["status"] for r in rows] == ["infeasible"] * 3
    assert rows[0]["reason"] == "U_bar_empty(y)"  # the wall axis: the largest W
    assert rows[1]["reason"] == "Z_not_in_X(z)"
    assert rows[2]["reason"] == "x0_not_in_XN" and rows[2]["x0_in_XN"] == "0"
    for r in rows:
        assert r["detail"] and r["pareto_best"] == "0"
        assert float(r["Z_area_y"]) > 0  # Z metrics are still reported
        assert r["modified_cost_mean"] == "" and r["tube_cost_mean"] == ""
    assert float(rows[0]["u_bar_bound_y"]) < 0
    assert rows[2]["XN_area_y"] != ""  # the design succeeded: its sets are reported
    assert res.pareto == []
    from offboard.commands.tune import pareto_text

    text = pareto_text(res)
    assert "(none" in text and "Z_not_in_X(z)" in text and "x0_not_in_XN" in text


@pytest.mark.slow
def test_plots_of_an_all_infeasible_sweep(tmp_path):
    from offboard.commands.tune import PLOTS, write_plots

    sc = load_scenario(None)
    spec = tuning.SweepSpec(sc, tuning.grid([(0.9, 0.8), (0.05, 0.02)], [(0.9, 0.8)], base=sc), runs=1, steps=5)
    res = tuning.run_sweep(spec, workers=1)
    assert all(r["status"] == "infeasible" for r in res.rows)
    paths = write_plots(res, tmp_path)
    assert [p.name for p in paths] == list(PLOTS) and all(p.stat().st_size > 5000 for p in paths)


def test_axis_tube_agrees_with_the_design():
    sc = load_scenario(None).with_poles((0.7, 0.6), (0.9, 0.8))
    d = TubeDesign(sc)
    for i, ax in enumerate(d.axes):
        t = tuning.axis_tube(sc, i)
        assert t["Z"].volume == pytest.approx(ax.Z.volume, rel=1e-9)
        assert t["u_bar_bound"] == pytest.approx(float(ax.u_bar_bound[0]), rel=1e-9)
        assert t["z_in_x"] and not t["u_bar_empty"]
    bad = load_scenario(None).with_poles((0.05, 0.02), None)
    assert tuning.axis_tube(bad, 1)["u_bar_empty"]
    with pytest.raises(ConfigError):
        TubeDesign(bad)
    far = load_scenario(None).with_poles((0.9, 0.8), None)
    assert not tuning.axis_tube(far, 2)["z_in_x"] and tuning.axis_tube(far, 1)["z_in_x"]
    with pytest.raises(ConfigError):
        TubeDesign(far)


def test_non_dominated():
    P = np.array([[1, 1], [2, 2], [0, 3], [1, 1], [3, 0], [2, 0.5]])
    assert tuning.non_dominated(P).tolist() == [True, False, True, True, True, True]


@pytest.mark.parametrize("text, ok", [("6", [6]), ("0..8", list(range(9))), ("4,2,4", [2, 4])])
def test_parse_iterations(text, ok):
    assert tuning.parse_iterations(text) == ok


@pytest.mark.parametrize("argv, where", [
    (["--k-poles", "1.2,0.3"], "--k-poles"),
    (["--k-poles", "0.5"], "--k-poles"),
    (["--k-poles", "0.5,0.5"], "--k-poles"),
    (["--kf-poles", "a,b"], "--kf-poles"),
    (["--z-iterations", "8..2"], "--z-iterations"),
    (["--eps", "0"], "--eps"),
    (["--workers", "0"], "--workers"),
    (["--runs", "-1"], "--runs"),
    (["--scheduler", "localhost"], "--scheduler"),
    (["--scenario", "/nonexistent/s.toml"], "scenario"),
])
def test_cli_bad_arguments_exit_2(tmp_path, capsys, argv, where):
    code = main(["tune", *argv, "--runs" if "--runs" not in argv else "--steps", "1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("offboard tune: error: ") and where in err


def test_cli_exit_2_in_a_subprocess(tmp_path):
    p = subprocess.run([sys.executable, "-m", "offboard", "tune", "--k-poles", "0.3,1.0", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1 and "--k-poles" in p.stderr


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_cli_writes_csv_plots_and_prints_the_pareto_choice(tmp_path, capsys):
    out = tmp_path / "tune"
    code = main(["tune", "--k-poles", "0.3,0.2 0.9,0.8", "--kf-poles", "0.9,0.8 0.8,0.6", "--z-iterations", "2,6",
                 "--runs", "1", "--steps", "20", "--workers", "1", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    rows = parse((out / "tuning.csv").read_text())
    assert len(rows) == 8 and list(rows[0]) == list(tuning.COLUMNS)
    assert [r["z_iterations"] for r in rows[:2]] == ["2", "6"]
    # the RPI sequence of Olaru et al. shrinks: Z_6 inside Z_2 (smaller area, at least as many vertices)
    assert float(rows[1]["Z_area_y"]) < float(rows[0]["Z_area_y"])
    assert int(rows[1]["Z_vertices_y"]) >= int(rows[0]["Z_vertices_y"])
    assert "Pareto-best of 8" in text and "infeasible:" in text
    best = [r["combination"] for r in rows if r["pareto_best"] == "1"]
    assert best and all(any(line.split()[0] == b for line in text.splitlines() if line.strip()) for b in best)
    assert (out / "tuning_columns.txt").read_text().splitlines()[0].startswith("combination: ")
    for name in ("tune_z.png", "tune_u_bar.png", "tune_terminal.png", "tune_pareto.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
