"""A Monte Carlo sample as a plant / disturbance / sensor override: what ``twmr hil --sample FILE`` applies.

``twmr montecarlo`` writes one file per worst case (``OUT/worst/run-K.toml``,
``twmr.report.mcjob.sample_toml``). ``load_sample(path, plant, scen)`` returns the
plant preset with the sample's Mw, Mb, R, L, D (the sensor geometry follows
the robot, as in the Monte Carlo runs), the scenario with its matched
sinusoid replaced by the sample's (amplitude and phase per wheel), and a
sensor wrapper adding the sample's IMU biases. Sensor noise and the control
delay are not replayed (the HIL lockstep has neither); a warning says so
when the sample has them.
"""

from __future__ import annotations

import tomllib
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

from twmr.errors import UsageError
from twmr.sim.disturbances import Disturbances, MatchedSinusoid
from twmr.sim.plant import Params, Plant
from twmr.sim.plant import plant as make_plant
from twmr.sim.scenarios import Scenario
from twmr.sim.sensors import RawInput, SensorModel, _q16


class SampleWarning(UserWarning):
    """Part of a sample cannot be replayed in the HIL."""


class BiasedSensors:
    """A ``SensorModel`` whose IMU channels (tilt, tilt rate, yaw rate) read the true value plus a bias."""

    def __init__(self, inner: SensorModel, bias: tuple[float, float, float]) -> None:
        self.inner = inner
        self.bias = bias

    def measure(self, x: Any, position_ref_m: float, heading_ref_rad: float) -> RawInput:
        raw = self.inner.measure(x, position_ref_m, heading_ref_rad)
        b = self.bias
        return raw._replace(
            pitch_raw=_q16((float(x[0]) + b[0]) * 8192.0),
            pitch_rate_raw=_q16((float(x[1]) + b[1]) * 1024.0),
            yaw_rate_raw=_q16((float(x[5]) + b[2]) * 1024.0),
        )

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def load_sample(path: Path | str, pl: Plant, scen: Scenario) -> tuple[Plant, Scenario, tuple[float, float, float]]:
    """(plant, scenario, IMU biases) of the sample file ``path`` applied to ``pl`` and ``scen``."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as exc:
        raise UsageError(f"--sample {p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"--sample {p}: not valid TOML: {exc}") from None
    try:
        meta = data.get("sample", {})
        if meta.get("scenario") not in (None, scen.name):
            raise UsageError(f"--sample {p}: sample of scenario {meta['scenario']!r}, not {scen.name!r}")
        pt = data["plant"]
        params = Params(
            mw_kg=float(pt["mw_kg"]),
            mb_kg=float(pt["mb_kg"]),
            r_m=float(pt["r_m"]),
            l_m=float(pt["l_m"]),
            d_m=float(pt["d_m"]),
            g_mps2=float(pt.get("g_mps2", pl.params.g_mps2)),
        )
        new_pl = make_plant(str(pt.get("preset", pl.name)), params)
        d = data["disturbance"]
        sin = MatchedSinusoid(
            float(d["amp_left_nm"]),
            float(d["amp_right_nm"]),
            float(d["omega_rps"]),
            float(d["phase_left_rad"]),
            float(d["phase_right_rad"]),
        )
        s = data.get("sensors", {})
        bias = (
            float(s.get("tilt_bias_rad", 0.0)),
            float(s.get("tilt_rate_bias_radps", 0.0)),
            float(s.get("yaw_rate_bias_radps", 0.0)),
        )
        noise = [float(s.get(k, 0.0)) for k in ("tilt_noise_rad", "tilt_rate_noise_radps", "yaw_rate_noise_radps")]
        delay = int(data.get("timing", {}).get("delay_periods", 0))
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"--sample {p}: missing or malformed entry ({exc})") from None
    if any(noise) or delay:
        warnings.warn(
            f"--sample {p.name}: sensor noise and the {delay}-period control delay are not replayed in the HIL",
            SampleWarning,
            stacklevel=2,
        )
    dist = scen.disturbances
    parts = dist.parts if isinstance(dist, Disturbances) else (dist,)
    rest = tuple(q for q in parts if not isinstance(q, MatchedSinusoid))
    new_scen = replace(scen, disturbances=Disturbances((sin, *rest)))
    return new_pl, new_scen, bias
