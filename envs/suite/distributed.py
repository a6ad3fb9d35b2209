"""Suite campaigns on a Ray cluster: ``evaluate.py --ray [ADDRESS]`` (docs/ray.md).

A campaign (:func:`envs.suite.runner.run_campaign`) is split into Ray tasks,
one per controller x test x block of repetitions
(:func:`plan_tasks`); each task simulates its runs in a plant of its own
(:func:`envs.suite.runner.simulate_block`) and the driver merges the blocks
with :func:`envs.suite.runner.merge_blocks`, the merge of the local run: every
run is independent of the others in a plant, and repetition ``k`` of a test
has the same conditions in any block, so ``results.json`` is byte-identical
to the local run's apart from its ``"timing"`` key, and the figures and the
report are the same.

Controllers travel as data: a baseline as its factory (pickled), a policy
(``--policy [NAME=]PATH``) as the bytes of its files, read on the driver
(:func:`policy_files`) and put once into Ray's object store; a worker writes
them into a temporary folder of its own and loads them there
(:func:`envs.suite.policy.load_policy`), so the cluster needs no shared disk,
only this package installed (the same commit).  A task whose worker dies is
run again by Ray (``max_retries``); its result does not depend on the attempt.

Ray is an optional extra (``pip install -e '.[ray]'``): :func:`require_ray`
says so in one line where it is missing.

>>> plan_tasks(["T01", "EN6"], ["msg1", "none"], reps=3, block_reps=2)[:3]
[('T01', 'msg1', (0, 1)), ('T01', 'msg1', (2,)), ('T01', 'none', (0, 1))]
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from envs.model.run import DEFAULT_MAX_TIME_S

from .programme import Suite
from .runner import Block, Campaign, check_controllers, check_reps, make_controller, merge_blocks, simulate_block

#: what a missing extra says (evaluate.py and train.py print it and exit with status 2)
RAY_MISSING = "--ray needs the optional extra 'ray', which is not installed: pip install -e '.[ray]'"
#: size above which a policy's files are refused for shipping [bytes]
MAX_POLICY_BYTES = 256 * 2**20
DEFAULT_MAX_RETRIES = 3


def require_ray():
    """The ``ray`` module; ``ValueError`` with :data:`RAY_MISSING` when the extra is not installed."""
    try:
        import ray
    except ImportError:
        raise ValueError(RAY_MISSING) from None
    return ray


def connect(address: str | None = None, **init_kw) -> bool:
    """Connect to the Ray cluster at ``address`` (``None``: ``RAY_ADDRESS``, a running local one, else a new one).

    Returns True when this call started the connection (the caller then shuts
    it down), False when Ray was already initialised in this process.  A
    cluster that cannot be reached raises ``ValueError`` with one line.
    """
    ray = require_ray()
    if ray.is_initialized():
        return False
    kw = {"log_to_driver": True, "include_dashboard": False}
    kw.update(init_kw)
    if address:
        kw.pop("include_dashboard")  # a setting of a new cluster only
        _check_reachable(address)
    try:
        ray.init(address=address or None, **kw)
    except (ConnectionError, RuntimeError, ValueError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"--ray {address or ''}: no Ray cluster to connect to ({type(e).__name__}: {msg})".replace(
                "--ray :", "--ray:"
            )
        ) from None
    return True


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """``ValueError`` when ``HOST:PORT`` (or ``ray://HOST:PORT``) does not accept a connection (Ray would retry on)."""
    import socket

    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto", "local" or a form Ray reads itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise ValueError(
            f"--ray {address}: no Ray cluster to connect to ({e.strerror or type(e).__name__} at "
            f"{host}:{port}; start one with ray start --head, see docs/ray.md)"
        ) from None


# --- controllers as data ---------------------------------------------------------------------
@dataclass(frozen=True)
class PolicyFiles:
    """A policy's files as bytes: ``files`` (relative name -> bytes) and the ``entry`` to load among them."""

    files: dict[str, bytes]
    entry: str  # "." for the folder itself, else a file name in it
    trust_pickle: bool = False

    @property
    def digest(self) -> str:
        """A hash of the names and contents (a worker's cache key)."""
        h = hashlib.sha256()
        for name in sorted(self.files):
            h.update(name.encode() + b"\0" + hashlib.sha256(self.files[name]).digest())
        h.update(self.entry.encode() + (b"\1" if self.trust_pickle else b"\0"))
        return h.hexdigest()


def policy_files(path: str | Path, trust_pickle: bool = False) -> PolicyFiles:
    """The bytes of what ``load_policy(path)`` reads: a folder's (or a ``.zip``'s folder's) files, else the file.

    A run or policy folder ships its own files, not its subfolders
    (``checkpoints/``, ``best/``, ``tb/``): ``model.zip``, ``env.json``, the
    normalisation and ``gate.json`` are beside each other.
    """
    p = Path(path)
    if p.is_dir():
        folder, entry = p, "."
    elif p.suffix == ".zip":  # model.zip reads env.json, the normalisation and gate.json beside it
        folder, entry = p.parent, p.name
    else:
        folder, entry = None, p.name
    files = {}
    paths = sorted(f for f in folder.iterdir() if f.is_file()) if folder is not None else [p]
    for f in paths:
        files[f.name] = f.read_bytes()
    size = sum(len(b) for b in files.values())
    if size > MAX_POLICY_BYTES:
        raise ValueError(
            f"--policy {str(path)!r}: {size / 2**20:.0f} MiB of files to ship to the workers "
            f"(at most {MAX_POLICY_BYTES / 2**20:.0f} MiB)"
        )
    return PolicyFiles(files=files, entry=entry, trust_pickle=bool(trust_pickle))


_MATERIALISED: dict[str, Path] = {}  # digest -> folder, per worker process


def _materialise(pf: PolicyFiles) -> Path:
    """The path to load of ``pf``, written once per process into a temporary folder."""
    d = pf.digest
    if d not in _MATERIALISED:
        folder = Path(tempfile.mkdtemp(prefix=f"wsp_policy_{d[:12]}_"))
        for name, data in pf.files.items():
            (folder / name).write_bytes(data)
        _MATERIALISED[d] = folder
    folder = _MATERIALISED[d]
    return folder if pf.entry == "." else folder / pf.entry


def build_controller(name: str, spec):
    """A controller from its spec: :class:`PolicyFiles` (loaded here), else the controller or factory itself."""
    if isinstance(spec, PolicyFiles):
        from .policy import load_policy

        _, ctrl = load_policy(f"{name}={_materialise(spec)}", trust_pickle=spec.trust_pickle)
        return ctrl
    return make_controller(spec)


# --- the tasks -------------------------------------------------------------------------------
def plan_tasks(
    ids: Sequence[str], names: Sequence[str], reps: int, block_reps: int | None = None
) -> list[tuple[str, str, tuple[int, ...]]]:
    """The campaign's tasks ``(test, controller, repetitions)``: blocks of ``block_reps`` (default all) repetitions."""
    b = reps if block_reps is None else int(block_reps)
    if b < 1:
        raise ValueError(f"block_reps={b}: expected a positive number")
    return [(i, n, tuple(range(k0, min(k0 + b, reps)))) for i in ids for n in names for k0 in range(0, reps, b)]


def run_task(
    suite: Suite,
    name: str,
    spec,
    test: str,
    ks: Sequence[int],
    seed: int,
    effects: frozenset | None,
    keep_reps: Sequence[int],
    max_time_s: float,
) -> tuple[Block, dict]:
    """One task: controller ``name`` on repetitions ``ks`` of ``test`` (what a Ray worker runs); block and timing."""
    import numba

    t0, c0 = time.perf_counter(), time.process_time()
    numba.set_num_threads(1)  # a task holds one CPU of the cluster
    ctrl = build_controller(name, spec)
    block = simulate_block(
        suite,
        {name: ctrl},
        [test],
        ks,
        seed=seed,
        effects=effects,
        keep_reps=[k for k in keep_reps if k in ks],
        max_time_s=max_time_s,
    )
    return block, {
        "task_s": time.perf_counter() - t0,
        "task_cpu_s": time.process_time() - c0,
        "pid": os.getpid(),
        "node": _node(),
    }


def _node() -> str:
    try:
        import ray
    except ImportError:
        return "local"
    if not ray.is_initialized():  # outside a worker (get_runtime_context would start Ray)
        return "local"
    return ray.get_runtime_context().get_node_id()[:12]


@dataclass
class RayPlan:
    """How a campaign is split and run on the cluster."""

    block_reps: int | None = None  # repetitions per task (default: all of a test)
    max_retries: int = DEFAULT_MAX_RETRIES  # runs of a task again after its worker died
    num_cpus: float = 1.0  # CPUs a task holds
    extra: dict = field(default_factory=dict)  # more options of the remote function


@dataclass
class PendingCampaign:
    """A campaign whose tasks are planned (:func:`prepare_campaign_ray`), then submitted and collected."""

    suite: Suite
    ids: list[str]
    added: list[str]
    reps: int
    seed: int
    effects: frozenset | None
    names: list[str]
    roles: dict[str, str]
    tasks: list[tuple[str, str, tuple[int, ...]]]
    args: list[tuple]  # per task: the remote function's arguments
    remote: object  # the Ray remote function
    t_start: float
    cpu_start: float
    block_reps: int | None
    refs: dict = field(default_factory=dict)  # task index -> ObjectRef, once submitted

    def expected_s(self, j: int) -> float:
        """[s] the braking time of task ``j``'s test times its repetitions: its order of submission."""
        from .runner import _expected_s

        i, _, ks = self.tasks[j]
        return _expected_s(self.suite.test(i)) * len(ks)


def prepare_campaign_ray(
    suite: Suite,
    controllers: Mapping[str, object],
    roles: Mapping[str, str] | None = None,
    tests: Sequence[str] | None = None,
    reps: int | None = None,
    seed: int = 0,
    effects: frozenset | None = None,
    keep_reps: Sequence[int] = (0,),
    max_time_s: float = DEFAULT_MAX_TIME_S,
    plan: RayPlan | None = None,
) -> PendingCampaign:
    """Check a campaign, put its suite and controllers into the object store and plan its tasks (none run yet)."""
    ray = require_ray()
    plan = plan or RayPlan()
    t_start, cpu_start = time.perf_counter(), time.process_time()
    reps = check_reps(suite, reps)
    ids, added = suite.select(list(tests) if tests is not None else None)
    roles = check_controllers(controllers, roles)
    suite_ref = ray.put(suite)
    spec_refs = {n: ray.put(s) for n, s in controllers.items()}
    remote = ray.remote(num_cpus=plan.num_cpus, max_retries=plan.max_retries, **plan.extra)(run_task)
    tasks = plan_tasks(ids, list(controllers), reps, plan.block_reps)
    args = [
        (suite_ref, n, spec_refs[n], i, ks, int(seed), effects, tuple(keep_reps), float(max_time_s))
        for i, n, ks in tasks
    ]
    return PendingCampaign(
        suite, ids, added, reps, seed, effects, list(controllers), roles, tasks, args, remote, t_start, cpu_start,
        plan.block_reps,
    )  # fmt: skip


def submit_campaigns(pending: Sequence[PendingCampaign]) -> None:
    """Submit the tasks of every campaign in ``pending``, the longest first over all of them.

    The last tasks to start are then short ones whichever campaign they belong to: a sweep's cells
    run side by side on the cluster instead of one after another.
    """
    order = sorted(
        ((-p.expected_s(j), k, j) for k, p in enumerate(pending) for j in range(len(p.tasks))),
    )
    for _, k, j in order:
        p = pending[k]
        p.refs[j] = p.remote.remote(*p.args[j])


def collect_campaign(p: PendingCampaign, progress: bool = False) -> Campaign:
    """Wait for a submitted campaign's tasks and merge their blocks, as the local runner does."""
    ray = require_ray()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(p.tasks), unit="task", desc=f"suite {p.suite.name} on ray", leave=False)
    pending = {r: j for j, r in p.refs.items()}
    results: dict[int, tuple[Block, dict]] = {}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for r in ready:
            results[pending.pop(r)] = ray.get(r)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    n_tasks = len(p.tasks)
    blocks = [results[j][0] for j in range(n_tasks)]
    camp = merge_blocks(p.suite, p.ids, p.added, p.reps, p.seed, p.effects, p.names, p.roles, blocks)
    t_sim = sum(b.timing["simulate_s"] for b in blocks)
    env_steps = sum(b.env_steps for b in blocks)
    n_runs = sum(len(b.rows) for b in blocks)
    cycles = sum(b.timing["cycles"] for b in blocks)
    task_s = [results[j][1]["task_s"] for j in range(n_tasks)]
    task_cpu_s = [results[j][1]["task_cpu_s"] for j in range(n_tasks)]
    wall = time.perf_counter() - p.t_start
    camp.timing = {
        "wall_s": round(wall, 3),
        "cpu_s": round(time.process_time() - p.cpu_start, 3),
        "simulate_s": round(t_sim, 3),
        "metrics_s": round(sum(b.timing["metrics_s"] for b in blocks) + camp.timing["merge_s"], 3),
        "env_steps": env_steps,
        "runs": n_runs,
        "cycles": cycles,
        "env_steps_per_s": round(env_steps / t_sim, 1) if t_sim > 0 else math.nan,
        "ray": {
            "tasks": n_tasks,
            "block_reps": p.block_reps or p.reps,
            "cluster_cpus": ray.cluster_resources().get("CPU"),
            "workers": len({(r[1]["node"], r[1]["pid"]) for r in results.values()}),
            "task_s_sum": round(sum(task_s), 3),
            "task_s_max": round(max(task_s), 3),
            "task_cpu_s_sum": round(sum(task_cpu_s), 3),
            "task_s": [round(t, 3) for t in task_s],
            "task_cpu_s": [round(t, 3) for t in task_cpu_s],
        },
    }
    return camp


def run_campaign_ray(
    suite: Suite,
    controllers: Mapping[str, object],
    roles: Mapping[str, str] | None = None,
    tests: Sequence[str] | None = None,
    reps: int | None = None,
    seed: int = 0,
    effects: frozenset | None = None,
    progress: bool = False,
    keep_reps: Sequence[int] = (0,),
    max_time_s: float = DEFAULT_MAX_TIME_S,
    plan: RayPlan | None = None,
) -> Campaign:
    """:func:`envs.suite.runner.run_campaign` as Ray tasks on the connected cluster (:func:`connect` first).

    ``controllers``: name -> a controller, its factory (shipped pickled through the object store:
    a class or function by reference, an instance with its constants) or :class:`PolicyFiles`
    (a policy's files as bytes); the references included, as for the local runner
    (:func:`envs.suite.cli.resolve_controllers`).  The campaign equals the local one
    except for its ``timing``, which holds the driver's wall and CPU time,
    the tasks' summed simulation time and each task's wall and CPU time
    (``task_s``, ``task_cpu_s``).  It is :func:`prepare_campaign_ray`, :func:`submit_campaigns`
    and :func:`collect_campaign` of the one campaign; a sweep submits all its cells' tasks at once.
    """
    p = prepare_campaign_ray(suite, controllers, roles, tests, reps, seed, effects, keep_reps, max_time_s, plan)
    submit_campaigns([p])
    return collect_campaign(p, progress)


def projected_wall(task_s: Sequence[float], workers: int, overhead_s: float = 0.0) -> float:
    """[s] wall time of tasks of the given times on ``workers`` (longest first onto the least-loaded worker).

    A projection for a larger cluster from one campaign's ``timing.ray.task_s``
    (docs/ray.md), plus a fixed ``overhead_s`` (connecting, shipping, merging).

    >>> projected_wall([4.0, 3.0, 2.0, 1.0], 2)
    5.0
    """
    import heapq

    load = [0.0] * max(1, int(workers))
    for t in sorted(task_s, reverse=True):
        heapq.heapreplace(load, load[0] + float(t))
    return max(load) + overhead_s
