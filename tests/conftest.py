import json

import pytest
import torch

from torchdrift.sim.scenarios import ExperimentConfig

# One intra-op thread, as the CLI uses: tiny tensors run faster, and reductions split over
# two threads round differently from run to run (1e-6 N in a 3 kN drive force).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def float64_default():
    """Tests run in float64 unless they ask for float32 explicitly."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    torch.manual_seed(0)
    yield
    torch.set_default_dtype(previous)


def random_drift_states(n, generator=None):
    """``[n, 3]`` states around drift equilibria and ``[n, 2]`` inputs."""
    g = generator or torch.Generator().manual_seed(1)
    x = torch.stack((8 + 12 * torch.rand(n, generator=g),
                     -0.7 + 0.8 * torch.rand(n, generator=g),
                     -0.2 + 1.2 * torch.rand(n, generator=g)), -1)
    u = torch.stack((-0.5 + 0.6 * torch.rand(n, generator=g),
                     -1000 + 6000 * torch.rand(n, generator=g)), -1)
    return x, u


# A small, fast version of the protocol: short horizon, few ADMM iterations, a near-circle
# of radius 15 m (about 94 m, 7-8 s a lap).
# Single-arm unless a test asks for the nominal twin. On the paper's 10 Hz design, which
# the mechanisms the tests check (batching, logs, faults, options) do not depend on; the
# library's default design has its own tests (test_config.py, test_closed_loop.py).
SMALL = {"design": "paper", "ocp": {"horizon": 8}, "admm": {"max_iterations": 12},
         "track": {"r_min": 15.0, "r_max": 15.0, "transition": 1.0, "tight_arc": 1.0},
         "gp": {"capacity": 20, "iterations": 30, "restarts": 0},
         "protocol": {"nominal_arm": False}}


def small_mapping(**overrides) -> dict:
    """``SMALL`` with ``overrides`` (tables merged key by key)."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in SMALL.items()}
    for key, value in overrides.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    return data


def small_toml(path, extra: str = ""):
    """``SMALL`` written as the TOML file ``path``, then ``extra`` (its lines land in
    ``[protocol]``, the last section)."""
    lines = [f"{k} = {json.dumps(v)}" for k, v in SMALL.items() if not isinstance(v, dict)]
    for section, values in SMALL.items():
        if isinstance(values, dict):
            lines.append(f"[{section}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


def small_config(**overrides) -> ExperimentConfig:
    return ExperimentConfig.from_dict(small_mapping(**overrides))
