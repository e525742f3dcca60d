"""A real one-node SLURM (Debian's 22.05, slurm/local_cluster.sh): a multi-seed sweep through
hydra/launcher=slurm with one job requeued mid-run, and the multi-node sbatch's srun + Lightning DDP.

`make test-slurm` runs these (`pytest -m slurm`). They start the daemons and stop them at the end;
where no SLURM can be started (no root, no package registry), they FAIL and say why.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from _runs import EXACT_RESUME, PY, REPO, env, metrics, run, tiny_dataset, tiny_train_args, wait_for  # noqa: F401

pytestmark = pytest.mark.slurm
CLUSTER = REPO / "slurm" / "local_cluster.sh"


def _sh(*cmd: str, check: bool = True, timeout: float = 60) -> str:
    r = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({r.returncode}): {r.stdout}{r.stderr}")
    return r.stdout


@pytest.fixture(scope="module")
def cluster():
    try:
        r = subprocess.run(["bash", str(CLUSTER), "start"], capture_output=True, text=True, timeout=1200)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.fail(f"no SLURM could be started on this machine: {e}")
    if r.returncode != 0:
        pytest.fail(f"no SLURM could be started on this machine (slurm/local_cluster.sh start):\n{r.stdout}{r.stderr}")
    try:
        yield
    finally:
        subprocess.run(["scancel", "--user=root"], capture_output=True)
        subprocess.run(["bash", str(CLUSTER), "stop"], capture_output=True, text=True, timeout=120)


def _state(job: str) -> str:
    return _sh("squeue", "-h", "-j", job, "-o", "%T", check=False).strip()


def test_multi_seed_sweep_on_slurm_resumes_a_requeued_job(cluster, tmp_path: Path, tiny_dataset: Path) -> None:
    steps = 24
    # Every run holds after step 4 (its checkpoint written) until `release` exists: the requeue lands
    # mid-run however fast the machine is; the requeued run finds the file and passes straight through.
    release = tmp_path / "release"
    tiny = [*tiny_train_args(tiny_dataset, steps=steps, every=4), EXACT_RESUME,
            "++callbacks.hold._target_=anchoralign.testing.hold.HoldAtStep", "++callbacks.hold.step=4",
            f"++callbacks.hold.until={release}"]
    # ${now:} is resolved once at launch; a requeued task must land in the same job directory.
    sweep_root = tmp_path / "multirun"
    client = subprocess.Popen(
        [PY, "train.py", "-m", "+sweep=multi_seed", "+experiment=anchor_align", "seed=0,1", *tiny,
         "hydra/launcher=slurm", "hydra.launcher.gpus_per_node=null", "hydra.launcher.cpus_per_task=1",
         "hydra.launcher.mem_gb=3", "hydra.launcher.timeout_min=60", "hydra.launcher.partition=debug",
         f"hydra.sweep.dir={sweep_root}/" + "${now:%H-%M-%S}"],
        cwd=REPO, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    array = None
    try:
        # The uninterrupted reference: the same job (seed 0) as a plain run beside the sweep.
        ref = tmp_path / "ref"
        ref_proc = subprocess.Popen([PY, "train.py", "+experiment=anchor_align", "seed=0", *tiny, f"hydra.run.dir={ref}"],
                                    cwd=REPO, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wait_for(lambda: any(sweep_root.glob("*/0/checkpoints/step_000004.ckpt")) or client.poll() is not None,
                 1200, "job 0's first periodic checkpoint")
        assert client.poll() is None, f"the sweep ended before the requeue:\n{client.stdout.read()[-4000:]}"
        (sweep,) = sweep_root.iterdir()
        array = _sh("squeue", "-h", "-o", "%F", "-n", "train").split()[0]
        job0 = f"{array}_0"
        _sh("scontrol", "requeue", job0)  # what preemption does: SIGTERM, kill, back to the queue
        wait_for(lambda: _state(job0) == "PENDING", 120, f"{job0} back in the queue")
        release.touch()
        _sh("scontrol", "update", f"JobId={job0}", "StartTime=now")  # requeued jobs wait 2 min otherwise
        out, _ = client.communicate(timeout=1800)
        assert client.returncode == 0, out[-6000:]
        ref_err = ref_proc.communicate(timeout=1200)[1]
        assert ref_proc.returncode == 0, ref_err[-4000:]

        info = _sh("scontrol", "show", "job", job0)
        assert re.search(r"Restarts=1\b", info), info
        log = "".join(p.read_text() for p in sorted((sweep / ".submitit" / job0).glob("*_log.*")))
        assert log.count("Starting with JobEnvironment") == 2, log[-4000:]
        # the first run was cut short: one completion (submitit's own log line; Hydra's logging echoes it)
        assert len(re.findall(r"submitit INFO \([^)]*\) - Job completed successfully", log)) == 1, log[-4000:]
        resumed = re.search(r"Auto-resume: (\S+) already holds (\S+?);", log)
        assert resumed and resumed.group(1) == str(sweep / "0") and resumed.group(2) == "last.ckpt", log[-4000:]
        assert re.search(r"ExactResume: epoch \d+ resumes after batch \d+", log), log[-4000:]

        m0, m1, mr = metrics(sweep / "0"), metrics(sweep / "1"), metrics(ref)
        assert m0["global_step"] == m1["global_step"] == mr["global_step"] == steps
        for k in ("train/loss", "train/loss_action", "train/loss_anchor", "train/loss_align"):
            assert m0["final"][k] == pytest.approx(mr["final"][k], rel=1e-5, abs=1e-7), k
        assert m1["final"]["train/loss"] != m0["final"]["train/loss"]  # the other seed is another run
        print(f"requeued {job0}: resumed from {resumed.group(2)}; final train/loss {m0['final']['train/loss']:.6f} "
              f"(uninterrupted {mr['final']['train/loss']:.6f}); seed 1: {m1['final']['train/loss']:.6f}")
    finally:
        if client.poll() is None:
            client.kill()
        if array:
            subprocess.run(["scancel", array], capture_output=True)


@pytest.mark.ddp
def test_multinode_sbatch_runs_lightning_ddp_through_srun(cluster, tmp_path: Path, tiny_dataset: Path) -> None:
    """slurm/multinode_ddp.sbatch on 1 node x 2 tasks: srun starts both ranks, Lightning's
    SLURMEnvironment joins them over gloo (trainer=ddp_cpu stands in for trainer=ddp's GPUs)."""
    run_dir, out = tmp_path / "ddp", tmp_path / "ddp.out"
    e = env()
    e.update(ANCHORALIGN_TRAINER="ddp_cpu", ANCHORALIGN_RUN_DIR=str(run_dir))
    job = subprocess.run(
        ["sbatch", "--parsable", "--nodes=1", "--ntasks-per-node=2", "--gpus-per-node=0", "--cpus-per-task=1",
         "--mem=6G", "--time=60", f"--output={out}", str(REPO / "slurm" / "multinode_ddp.sbatch"),
         "+experiment=anchor_align", *tiny_train_args(tiny_dataset, steps=3, every=3)],
        cwd=REPO, env=e, capture_output=True, text=True, check=True).stdout.strip()
    try:
        wait_for(lambda: _state(job) == "", 1500, f"sbatch job {job} to finish", poll=1.0)
    finally:
        subprocess.run(["scancel", job], capture_output=True)
    text = out.read_text()
    assert "MEMBER: 2/2" in text and "distributed_backend=gloo" in text, text[-4000:]
    m = metrics(run_dir)
    assert m["global_step"] == 3, text[-4000:]
    assert (run_dir / ".hydra" / "config.yaml").is_file() and (run_dir / "checkpoints" / "last.ckpt").is_file()
