"""The honest tube's whole loop on the bundled vehicle as it is (its attitude loop, no estimate noise): identify
from one excitation flight, design from the result, fly the Monte Carlo over UDP with both controllers, and
every one-step residual of those flights lies in the identified W, every step in the tube, no violation."""

import asyncio
import json
import os
import tomllib

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.cli import main  # noqa: E402
from offboard.commands.demo import SimProcess  # noqa: E402


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_identified_W_holds_every_residual_of_the_udp_monte_carlo(tmp_path, capsys):
    truth, out = tmp_path / "truth.csv", tmp_path / "identified.toml"
    sim = SimProcess(autopilot="px4", seed=1, startup="instant",
                     extra=["--truth-log", str(truth), "--lockstep-timeout", "10"])  # lockstep exact under load
    loop = asyncio.new_event_loop()
    loop.run_until_complete(sim.start())
    try:
        code = main(["identify", "--connect", sim.url, "--out", str(out), "--truth", str(truth), "--json"])
    finally:
        loop.run_until_complete(sim.stop())
        loop.close()
    res = json.loads(capsys.readouterr().out)
    assert code == 0 and res["design"]["accepted"], res["design"].get("reason")
    scn = tomllib.loads(out.read_text())
    assert scn["model"]["kind"] == "first_order_lag" and scn["tube"]["method"] == "template"
    code = main(["montecarlo", "--scenario", str(out), "--loop", "udp", "--runs", "2", "--controller", "both",
                 "--strict", "--json"])
    mc = json.loads(capsys.readouterr().out)
    assert code == 0  # --strict: exit 1 if any step left the tube or any residual left W
    assert mc["tube_held"] is True
    for s in mc["controllers"].values():
        assert s["failed_runs"] == 0 and s["state_violations"] == 0 and s["input_violations"] == 0
        assert s["outside_tube"] == 0 and s["residual_outside_W"] == 0
        assert s["residual_steps"] >= 0.9 * s["steps"]  # the residuals were really computed
        assert np.isfinite(s["max_z_gauge"]) and s["max_z_gauge"] <= 1 + 1e-6
