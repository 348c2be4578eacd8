"""Scale-out on a real multi-node Ray cluster: two `ray start` nodes on this machine
(loopback addresses, 1 CPU each, their own temporary folder and ports), stopped at the end
by killing only their own processes.

A worker killed mid-task is retried; train_many and tune with relative paths write under
the driver's directory and a rerun does nothing; `evaluate --robustness --ray` with the
cluster options records Ray; a training whose worker is killed resumes from its checkpoint;
the nodes use loopback addresses; a node
that imports another fblin_gym is refused.  Slow (cluster start-up, workers importing
torch); the fast checks of the same code paths are in test_scale.py.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from fblin_gym.benchmark.executor import ray_available

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not ray_available(), reason="Ray not installed (.[scale])")]

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


NODE_IP = "127.0.0.2"
"""The nodes' address: a loopback one that Ray keeps (it replaces 127.0.0.1 and localhost
by the machine's network address)."""


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _ray_cli() -> list[str]:
    exe = shutil.which("ray")
    return [exe] if exe else [sys.executable, "-m", "ray.scripts.scripts"]


class LocalCluster:
    """A head and one more node, started with `ray start` (one CPU each)."""

    def __init__(self, pythonpaths: tuple[str, str]):
        self.temp = tempfile.mkdtemp(prefix="fbgs_", dir="/tmp")  # short: socket paths
        self.pythonpaths = pythonpaths
        self.address = None

    def _start(self, args: list[str], pythonpath: str, cwd: str) -> None:
        env = {**os.environ, "PYTHONPATH": pythonpath, "RAY_USAGE_STATS_ENABLED": "0"}
        r = subprocess.run([*_ray_cli(), "start", *args], env=env, cwd=cwd,
                           capture_output=True, text=True, timeout=180)
        if r.returncode != 0:
            raise RuntimeError(f"ray start failed: {r.stdout[-2000:]}{r.stderr[-2000:]}")

    def start(self) -> "LocalCluster":
        p = _free_ports(14)
        common = [f"--node-ip-address={NODE_IP}", "--num-cpus=1", "--num-gpus=0",
                  "--disable-usage-stats"]
        # started from a folder of its own: outputs must not land in the head's directory
        self.head_cwd = Path(self.temp) / "head_cwd"
        self.head_cwd.mkdir()
        self._start(["--head", f"--port={p[0]}", "--include-dashboard=false",
                     "--dashboard-host=127.0.0.1", f"--dashboard-port={p[13]}",
                     f"--temp-dir={self.temp}", f"--node-manager-port={p[1]}",
                     f"--object-manager-port={p[2]}", f"--dashboard-agent-listen-port={p[3]}",
                     f"--dashboard-agent-grpc-port={p[4]}", f"--metrics-export-port={p[5]}",
                     f"--runtime-env-agent-port={p[6]}", f"--min-worker-port={p[7]}",
                     f"--max-worker-port={p[7] + 40}", *common],
                    self.pythonpaths[0], str(self.head_cwd))
        self.address = f"{NODE_IP}:{p[0]}"
        # the gRPC ports Ray 2.61 binds on every interface (no option restricts them): the
        # GCS, each raylet's node and object managers, the core workers (their port range)
        self.wide_ports = {p[0], p[1], p[2], p[8], p[9], *range(p[7], p[7] + 81)}
        self._start([f"--address={self.address}", f"--node-manager-port={p[8]}",
                     f"--object-manager-port={p[9]}", f"--dashboard-agent-listen-port={p[10]}",
                     f"--dashboard-agent-grpc-port={p[11]}", f"--metrics-export-port={p[12]}",
                     f"--min-worker-port={p[7] + 41}", f"--max-worker-port={p[7] + 80}",
                     *common], self.pythonpaths[1], str(self.head_cwd))
        return self

    def pids(self) -> set[int]:
        """This cluster's processes: those naming its temporary folder, and their children."""
        procs = _processes()
        own = {pid for pid, (_, cmd) in procs.items() if self.temp in cmd}
        grew = True
        while grew:  # and their descendants
            kids = {pid for pid, (ppid, _) in procs.items() if ppid in own} - own
            grew = bool(kids)
            own |= kids
        return own

    def stop(self) -> None:
        """Stop this cluster's processes only (those naming its temporary folder, and their
        children), by process id."""
        own = self.pids()
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in own:
                try:
                    os.kill(pid, sig)
                except (ProcessLookupError, PermissionError):
                    pass
            t_end = time.time() + 15
            while time.time() < t_end and any(_alive(pid) for pid in own):
                time.sleep(0.2)
        shutil.rmtree(self.temp, ignore_errors=True)


def _processes() -> dict:
    """pid -> (parent pid, command line) of every process (Linux /proc)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out[int(d.name)] = (ppid, cmd)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _pythonpath() -> str:
    """This checkout and the tests first, then the caller's own ``PYTHONPATH``."""
    extra = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return os.pathsep.join([str(ROOT), str(TESTS), *extra])


@pytest.fixture(scope="module")
def cluster():
    import ray

    if ray.is_initialized():  # the tests connect to this cluster themselves
        ray.shutdown()
    c = LocalCluster((_pythonpath(), _pythonpath()))
    try:
        c.start()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.stop()


def _driver_env() -> dict:
    return {**os.environ, "PYTHONPATH": _pythonpath()}


def test_a_worker_killed_mid_task_is_retried_and_completes(cluster, tmp_path):
    import scale_tasks

    from fblin_gym.benchmark.executor import run_tasks

    th = threading.Thread(target=_wait_kill, args=(tmp_path / "pid_0",), daemon=True)
    th.start()
    (o,) = run_tasks(scale_tasks.slow_once, [str(tmp_path)], parallel=True,
                     address=cluster.address, retries=2)
    th.join(5)
    assert o.ok, o.traceback
    assert o.value == "done after 1 earlier attempt(s)" and o.attempts == 2
    assert sorted(p.name for p in tmp_path.glob("pid_*")) == ["pid_0", "pid_1"]
    # an error raised by the task itself is not retried
    (bad,) = run_tasks(scale_tasks.fails, [None], parallel=True, address=cluster.address,
                       retries=2)
    assert isinstance(bad.error, ValueError) and bad.attempts == 1
    # with no retries, the killed worker's task fails after one attempt
    d = tmp_path / "no_retry"
    d.mkdir()
    th = threading.Thread(target=_wait_kill, args=(d / "pid_0",), daemon=True)
    th.start()
    (o,) = run_tasks(scale_tasks.slow_once, [str(d)], parallel=True, address=cluster.address,
                     retries=0)
    assert not o.ok and o.attempts == 1 and "died" in str(o.error).lower()


def _listening(pids: set[int]) -> list[tuple[str, int]]:
    """``(host, port)`` of every TCP socket the processes ``pids`` listen on (``ss``)."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, timeout=30).stdout
    found = []
    for line in out.splitlines():
        if any(f"pid={pid}," in line for pid in pids):
            host, _, port = line.split()[3].rpartition(":")
            found.append((host.strip("[]"), int(port)))
    return found


@pytest.mark.skipif(not shutil.which("ss"), reason="needs ss (iproute2)")
def test_the_nodes_use_loopback_addresses_and_only_ray_core_ports_listen_wider(cluster):
    """Every address the cluster advertises is a loopback one; what listens beyond loopback
    is only the GCS, the raylets' node and object managers and the core workers, on the
    ports the fixture chose (Ray binds those on every interface)."""
    import ray
    import scale_tasks

    from fblin_gym.benchmark.executor import run_tasks

    (o,) = run_tasks(abs, [-3], parallel=True, address=cluster.address, retries=0)
    assert o.value == 3 and o.executor["node_ip"] == NODE_IP
    ray.init(address=cluster.address, log_to_driver=False)
    try:
        nodes = [n for n in ray.nodes() if n["Alive"]]
        assert len(nodes) == 2 and {n["NodeManagerAddress"] for n in nodes} == {NODE_IP}
        # with a task running, its worker listens too
        ref = ray.remote(num_cpus=1)(scale_tasks.sleep).remote(6)
        time.sleep(4)
        found = _listening(cluster.pids())
        ray.get(ref)
    finally:
        ray.shutdown()
    assert cluster.address.rpartition(":")[2] in {str(p) for _, p in found}  # the GCS
    wide = [(h, p) for h, p in found if not (h.startswith("127.") or h == "::1")]
    assert wide and all(h in ("*", "0.0.0.0", "::") for h, _ in wide), found
    assert {p for _, p in wide} <= cluster.wide_ports, (wide, sorted(cluster.wide_ports))


def _wait_kill(pid_file: Path) -> None:
    t_end = time.time() + 120
    while not pid_file.exists() and time.time() < t_end:
        time.sleep(0.2)
    time.sleep(0.5)
    os.kill(int(pid_file.read_text()), signal.SIGKILL)


def test_robustness_on_the_cluster_records_ray(cluster, tmp_path):
    """``evaluate --robustness --ray`` with the cluster options of sweep: the record names
    the cluster it ran on (asked while Ray was up)."""
    env_file = tmp_path / "env.json"
    env_file.write_text(json.dumps({"env_vars": {"FBLIN_GYM_TEST_RUNTIME_ENV": "1"}}))
    out = tmp_path / "robustness.json"
    r = _run(["-m", "fblin_gym.cli", "evaluate", "fblin_gym/DuffingPerturbed-v0",
              "--robustness", "--agent", "fl-physics", "--quick", "--no-progress", "--ray",
              "--address", cluster.address, "--retries", "1", "--runtime-env",
              str(env_file), "--out", str(out)], tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    rec = json.loads(out.read_text())
    assert len(rec["plants"]) == 10
    ex = rec["provenance"]["executor"]
    assert ex["kind"] == "ray" and ex["address"] == cluster.address


def _tiny_config(folder: Path) -> Path:
    fields = {"env_id": "fblin_gym/DuffingIdeal-v0", "n_points": 20, "eval_freq": 128,
              "eval_points": 20, "final_eval": False, "net_arch": [16, 16],
              "total_timesteps": 128, "n_envs": 2, "n_steps": 64, "batch_size": 32,
              "n_epochs": 1}
    path = folder / "rl_tiny.json"
    path.write_text(json.dumps({"args": fields}))
    return path


def _run(argv: list[str], cwd: Path, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], cwd=cwd, env=_driver_env(),
                          capture_output=True, text=True, timeout=timeout)


def test_train_many_and_tune_with_relative_paths_write_under_the_driver_dir(cluster,
                                                                           tmp_path):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("optuna")
    drv = tmp_path / "driver"
    drv.mkdir()
    cfg = _tiny_config(drv)
    many = ["-m", "baselines.rl.train_many", "--algo", "ppo", "--config", cfg.name,
            "--seeds", "0", "--out-root", "rel_runs", "--ray", "--address", cluster.address,
            "--no-progress"]
    r = _run(many, drv)
    assert r.returncode == 0, r.stdout + r.stderr
    cfg_json = drv / "rel_runs" / "ppo_duffingideal_s0" / "config.json"
    assert json.loads(cfg_json.read_text())["status"] == "done"
    assert (cfg_json.parent / "model.zip").is_file()
    assert not (cluster.head_cwd / "rel_runs").exists()
    # a rerun trains nothing and starts no Ray
    before = cfg_json.stat().st_mtime_ns
    r = _run(many, drv)
    assert r.returncode == 0 and "nothing to train" in r.stdout, r.stdout + r.stderr
    assert "skip" in r.stdout and cfg_json.stat().st_mtime_ns == before
    # tune: relative --out; the study and the trials under the driver's runs/rl/tune
    tune = ["-m", "baselines.rl.tune", "--algo", "ppo", "--config", cfg.name, "--n-trials",
            "1", "--trial-timesteps", "128", "--eval-freq", "128", "--startup-trials", "1",
            "--only", "learning_rate", "--ray", "--address", cluster.address,
            "--out", "rl_rel_tuned.json"]
    r = _run(tune, drv)
    assert r.returncode == 0, r.stdout + r.stderr
    rec = json.loads((drv / "tune_rel_tuned.json").read_text())
    assert [t["state"] for t in rec["trials"]] == ["COMPLETE"]
    assert (drv / "rl_rel_tuned.json").is_file()
    assert (drv / "runs" / "rl" / "tune" / "rl_rel_tuned.db").is_file()
    assert (drv / "runs" / "rl" / "tune" / "rl_rel_tuned" / "trial_000").is_dir()
    assert not (cluster.head_cwd / "runs").exists()
    r = _run(tune, drv)  # nothing left: no worker, no Ray
    assert r.returncode == 0 and "no worker started" in r.stdout, r.stdout + r.stderr


def test_a_training_whose_worker_is_killed_resumes_from_its_checkpoint(cluster, tmp_path):
    """train_many --ray: the worker training a run is SIGKILLed once the run has a
    checkpoint; Ray runs the task again, and that attempt resumes from the checkpoint to
    the same total of steps (the nodes share this machine's file system)."""
    pytest.importorskip("stable_baselines3")
    cfg = tmp_path / "rl_resume.json"
    cfg.write_text(json.dumps({"args": {
        "env_id": "fblin_gym/DuffingIdeal-v0", "n_points": 20, "eval_freq": 256,
        "eval_points": 20, "eval_realisations": 1, "final_eval": False, "net_arch": [8, 8],
        "total_timesteps": 1536, "n_envs": 2, "n_steps": 32, "batch_size": 32,
        "n_epochs": 1}}))
    run = tmp_path / "runs" / "ppo_duffingideal_s0"
    driver = subprocess.Popen(
        [sys.executable, "-m", "baselines.rl.train_many", "--algo", "ppo", "--config",
         str(cfg), "--seeds", "0", "--out-root", "runs", "--ray", "--address",
         cluster.address, "--retries", "1", "--checkpoint-freq", "256", "--no-progress"],
        cwd=tmp_path, env=_driver_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    try:
        t_end = time.time() + 600
        while not (run / "checkpoint" / "state.json").is_file() and time.time() < t_end \
                and driver.poll() is None:
            time.sleep(0.2)
        workers: list[int] = []  # (found by their process title, ray::_ray_call)
        while not workers and driver.poll() is None and time.time() < t_end:
            procs = _processes()
            workers = [pid for pid in cluster.pids()
                       if "_ray_call" in procs.get(pid, (0, ""))[1]]
            time.sleep(0.2)
        assert workers, (driver.communicate()[0] if driver.poll() is not None
                         else "no worker was training")
        for pid in workers:
            os.kill(pid, signal.SIGKILL)
        out, _ = driver.communicate(timeout=900)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == 0, out
    assert "(attempt 2)" in out
    done = json.loads((run / "config.json").read_text())
    assert done["status"] == "done" and done["timesteps"] == 1536
    assert [e["step"] for e in done["evaluations"]] == [0, 256, 512, 768, 1024, 1280, 1536]
    assert list(run.glob("progress.before-*.csv")), "the second attempt did not resume"
    assert not (run / "checkpoint").exists()


def test_a_node_with_another_fblin_gym_is_refused(tmp_path):
    """A second cluster whose second node imports a copy of fblin_gym with another version:
    the sweep is refused before any cell runs (exit status 2), naming the node."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
    other = tmp_path / "other"
    shutil.copytree(ROOT / "fblin_gym", other / "fblin_gym",
                    ignore=shutil.ignore_patterns("__pycache__", "data"))
    shutil.copytree(ROOT / "fblin_gym" / "data", other / "fblin_gym" / "data")
    init = other / "fblin_gym" / "__init__.py"
    init.write_text(init.read_text().replace('__version__ = "', '__version__ = "9.9.9+other-'))
    c = LocalCluster((_pythonpath(), os.pathsep.join([str(other), _pythonpath()])))
    try:
        c.start()
        sweep = tmp_path / "s.json"
        sweep.write_text(json.dumps({"protocol": "quick", "envs": ["fblin_gym/Duffing-v0"],
                                     "agents": ["open-loop"]}))
        r = subprocess.run([sys.executable, "-m", "fblin_gym.cli", "sweep", str(sweep),
                            "--out", str(tmp_path / "out"), "--address", c.address,
                            "--no-progress"], env=_driver_env(), capture_output=True,
                           text=True, timeout=600, cwd=tmp_path)  # (Ray gives workers the cwd)
        assert r.returncode == 2, r.stdout + r.stderr
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and "do not all run the driver's fblin_gym" in err[0]
        assert "9.9.9+other-" in err[0] and "--allow-mixed" in err[0]
        assert not list((tmp_path / "out").glob("Duffing-v0_*.json"))
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.stop()
