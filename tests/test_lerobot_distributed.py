"""Multi-process training of the ``eioc`` policy (``accelerate launch``, CPU, 2 processes).

Under ``accelerate launch`` every rank builds the policy; the Algorithm 2 fit must run once (on
rank 0) and reach every rank, and the gradient steps are LeRobot's DDP ones. Two checks:

* ``torch.distributed.run`` with 2 CPU processes (gloo) builds the policy on both ranks: the fit
  runs on rank 0 only and both ranks end with the state dict of a one-process fit;
* ``accelerate launch --multi_gpu --num_processes 2 -m lerobot.scripts.lerobot_train`` (on CPU:
  torchrun + gloo) trains with an effective batch of ``2 x batch_size`` and saves a checkpoint
  whose ensemble is the one-process fit (the learning rate is ``1e-10``, so two Adam steps move
  no parameter by more than ``2e-10``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

pytest.importorskip("lerobot.policies")
pytest.importorskip("accelerate")

from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from torch_eioc.data.lerobot import save_demonstrations
from torch_eioc.integrations.lerobot import LeRobotEIOCConfig, LeRobotEIOCPolicy
from torch_eioc.sim.point_mass import PointMassConfig, point_mass_demonstrations

REPO = "local/point_mass"
SMALL = {"n_modes": 2, "state_trees": 3, "trajectory_trees": 8, "em_iters": 1}
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    demos, _ = point_mass_demonstrations(
        PointMassConfig(n_per_mode=3, horizon=15),
        generator=torch.Generator().manual_seed(2),
        dtype=torch.float32,
    )
    root = tmp_path_factory.mktemp("dist") / "point_mass"
    save_demonstrations(demos, REPO, root=root)
    return root


@pytest.fixture(scope="module")
def one_process(dataset_root) -> LeRobotEIOCPolicy:
    cfg = LeRobotEIOCConfig(**SMALL, device="cpu", push_to_hub=False)
    return make_policy(cfg, ds_meta=LeRobotDatasetMetadata(REPO, root=dataset_root))


def _env() -> dict[str, str]:
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return {
        **os.environ,
        "PYTHONPATH": path,
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "WANDB_MODE": "disabled",
    }


WORKER = textwrap.dedent(
    """
    import json, sys
    import torch.distributed as dist
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from torch_eioc.integrations.lerobot import LeRobotEIOCConfig
    from torch_eioc.learn import EnsembleIOC

    root, out, small = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    dist.init_process_group("gloo")
    calls = []
    original = EnsembleIOC.fit
    def counted(self, *args, **kwargs):
        calls.append(1)
        return original(self, *args, **kwargs)
    EnsembleIOC.fit = counted
    cfg = LeRobotEIOCConfig(**small, device="cpu", push_to_hub=False)
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/point_mass", root=root))
    state = {k: v.tolist() for k, v in policy.state_dict().items()}
    fields = [policy.config.horizon, policy.config.dt, policy.config.mode_representatives]
    gathered = [None, None]
    dist.all_gather_object(gathered, {"calls": len(calls), "state": state, "fields": fields})
    if dist.get_rank() == 0:
        with open(out, "w") as f:
            json.dump(gathered, f)
    dist.destroy_process_group()
    """
)


def test_fit_runs_once_and_reaches_every_rank(dataset_root, one_process, tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "ranks.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node=2",
            f"--master_port={_free_port()}",
            str(script),
            str(dataset_root),
            str(out),
            json.dumps(SMALL),
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-5000:]
    ranks = json.loads(out.read_text())
    assert [r["calls"] for r in ranks] == [1, 0]
    expected = {k: v.tolist() for k, v in one_process.state_dict().items()}
    cfg = one_process.config
    for r in ranks:
        assert r["state"] == expected
        assert r["fields"] == [cfg.horizon, cfg.dt, cfg.mode_representatives]


def test_accelerate_launch_two_processes_on_cpu(dataset_root, one_process, tmp_path):
    accelerate = Path(sys.executable).parent / "accelerate"
    if not accelerate.exists():
        pytest.skip("accelerate is not installed next to the interpreter")
    out = tmp_path / "run"
    args = [
        str(accelerate),
        "launch",
        "--multi_gpu",  # with no GPU: torchrun processes on the CPU, gloo backend
        "--num_processes=2",
        "--num_machines=1",
        "--mixed_precision=no",
        "--dynamo_backend=no",
        f"--main_process_port={_free_port()}",
        "-m",
        "lerobot.scripts.lerobot_train",
        "--policy.type=eioc",
        *(f"--policy.{key}={value}" for key, value in SMALL.items()),
        "--policy.optimizer_lr=1e-10",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={REPO}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={out}",
        "--steps=2",
        "--save_freq=2",
        "--batch_size=8",
        "--num_workers=0",
        "--wandb.enable=false",
        "--env.discover_packages_path=torch_eioc.integrations.lerobot",
    ]
    proc = subprocess.run(
        args, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=400
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-6000:]
    assert "Effective batch size: 8 x 2 = 16" in log
    assert "Traceback" not in log, log[:3000]
    ckpt = LeRobotEIOCPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert ckpt.config.mode_representatives == one_process.config.mode_representatives
    for key, value in one_process.state_dict().items():
        saved = ckpt.state_dict()[key]
        if value.is_floating_point():
            torch.testing.assert_close(saved, value, rtol=0, atol=1e-6)  # lr 1e-10, 2 steps
        else:
            assert torch.equal(saved, value), key


def _free_port() -> int:
    """A TCP port free now (fixed ports collide when test runs share a machine)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
