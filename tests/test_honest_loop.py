"""The honest tube's whole loop on the bundled vehicle as it is (its attitude loop): identify from one excitation
flight, design from the result, fly the Monte Carlo over UDP with both controllers, and every one-step residual of
those flights lies in the identified W, every step in the tube, no violation.

Two vehicles: no estimate noise, on the paper's scenario; and the motion-capture-like estimate (sigma 1 cm,
2 cm/s, smooth as an EKF's), on the paper's scenario with K poles (0.8, 0.7) — with the paper's (0.7, 0.6) the
estimator's share of W makes KZ overflow U, which identify reports (and the design then refuses)."""

import json
import os
import tomllib
from importlib import resources

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.cli import main  # noqa: E402
from offboard.simproc import SimProcess  # noqa: E402


def _base(tmp_path, k_poles) -> list[str]:
    if k_poles is None:
        return []
    text = resources.files("offboard").joinpath("scenarios", "paper.toml").read_text()
    text = text.replace("k_poles = [0.7, 0.6]", f"k_poles = [{k_poles[0]}, {k_poles[1]}]")
    base = tmp_path / "base.toml"
    base.write_text(text)
    return ["--base", str(base)]


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("noise, k_poles", [("off", None), ("mocap", (0.8, 0.7))])
def test_identified_W_holds_every_residual_of_the_udp_monte_carlo(tmp_path, capsys, noise, k_poles):
    truth, out = tmp_path / "truth.csv", tmp_path / "identified.toml"
    with SimProcess(autopilot="px4", seed=1, startup="instant",
                    extra=["--truth-log", str(truth), "--lockstep-timeout", "10",  # lockstep exact under load
                           "--estimate-noise", noise]) as sim:
        code = main(["identify", "--connect", sim.url, "--out", str(out), "--truth", str(truth), "--json",
                     *_base(tmp_path, k_poles)])
    res = json.loads(capsys.readouterr().out)
    assert code == 0 and res["design"]["accepted"], res["design"].get("reason")
    scn = tomllib.loads(out.read_text())
    assert scn["model"]["kind"] == "first_order_lag" and scn["tube"]["method"] == "template"
    if noise == "mocap":  # W carries the estimator's one-step change, E its error: both measured, not zero
        assert res["W_split"]["sigmas"] == 5.0
        assert all(res["W_split"]["estimation"][ax]["sigma"][0] > 1e-4 for ax in "xyz")
        assert np.all(np.abs(scn["estimation"]["e_lower"]) > 0.01)
    code = main(["montecarlo", "--scenario", str(out), "--loop", "udp", "--runs", "2", "--controller", "both",
                 "--estimate-noise", noise, "--strict", "--json"])
    mc = json.loads(capsys.readouterr().out)
    assert code == 0  # --strict: exit 1 if any step left the tube or any residual left W
    assert mc["tube_held"] is True
    for s in mc["controllers"].values():
        assert s["failed_runs"] == 0 and s["state_violations"] == 0 and s["input_violations"] == 0
        assert s["outside_tube"] == 0 and s["residual_outside_W"] == 0
        assert s["residual_steps"] >= 0.9 * s["steps"]  # the residuals were really computed
        assert np.isfinite(s["max_z_gauge"]) and s["max_z_gauge"] <= 1 + 1e-6
