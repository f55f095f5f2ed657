"""A fake SLURM for the tests: ``sbatch``, ``sacct``, ``srun`` and ``scontrol`` as real executables.

:func:`install` writes the four commands into a ``bin/`` folder (Python scripts run by this
interpreter) that a test puts first on ``PATH``; they keep the queue in ``FAKE_SLURM_DIR``:

- ``sbatch SCRIPT``: records the script (its ``#SBATCH`` lines, the array and its ``%N``
  parallelism) as a new job, every task ``PENDING``; prints ``Submitted batch job N``;
- ``sacct -o JobID,State,NodeList --parsable2 -j N ...``: the recorded state of each task;
- ``srun [--output F] [--error F] [opts] CMD``: runs ``CMD`` once with its output appended to
  the files (``%A``, ``%a``, ``%j``, ``%t`` expanded), exits with its code;
- ``scontrol requeue N_I``: the task is ``PENDING`` again.

Nothing is scheduled by itself: the test is the scheduler (:func:`run_tasks` runs tasks with
the Slurm variables and at most the array's parallelism at once; :func:`set_state` marks a task,
e.g. ``OUT_OF_MEMORY`` with slurmstepd's line in its log).
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

_COMMON = r'''
import json, os, re, sys
from pathlib import Path
STATE = Path(os.environ["FAKE_SLURM_DIR"])
def jobs():
    return {p.stem: json.loads(p.read_text()) for p in sorted(STATE.glob("job_*.json"))}
def save(job):
    (STATE / f"job_{job['id']}.json").write_text(json.dumps(job))
'''

SBATCH = r'''
script = Path(sys.argv[-1]).read_text()
(STATE / "calls.log").open("a").write("sbatch\n")
opts = dict(re.findall(r"^#SBATCH --([a-z-]+)=?(.*)$", script, re.M))
n = (STATE / "next_id")
jid = int(n.read_text()) if n.exists() else 1000
n.write_text(str(jid + 1))
array, parallelism = None, None
if "array" in opts:
    m = re.match(r"0-(\d+)%(\d+)$", opts["array"])
    array, parallelism = int(m.group(1)) + 1, int(m.group(2))
tasks = [f"{jid}_{i}" for i in range(array)] if array else [str(jid)]
save({"id": jid, "script": script, "options": opts, "parallelism": parallelism,
      "states": {t: "PENDING" for t in tasks}})
print(f"Submitted batch job {jid}")
'''

SACCT = r'''
ids = [sys.argv[i + 1] for i, a in enumerate(sys.argv) if a == "-j"]
print("JobID|State|NodeList")
for job in jobs().values():
    if str(job["id"]) in ids:
        for task, state in job["states"].items():
            print(f"{task}|{state}|fakenode")
'''

SRUN = r'''
args, out, err = sys.argv[1:], None, None
while args and args[0].startswith("-"):
    flag = args.pop(0)
    if flag in ("--output", "--error"):
        path = args.pop(0)
        for key, var in (("%A", "SLURM_ARRAY_JOB_ID"), ("%a", "SLURM_ARRAY_TASK_ID"),
                         ("%j", "SLURM_JOB_ID")):
            path = path.replace(key, os.environ.get(var, ""))
        path = path.replace("%t", "0")
        if flag == "--output":
            out = path
        else:
            err = path
import subprocess
fo = open(out, "a") if out else None
fe = open(err, "a") if err else None
sys.exit(subprocess.call(args, stdout=fo, stderr=fe))
'''

SCONTROL = r'''
assert sys.argv[1] == "requeue", sys.argv
task = sys.argv[2]
for job in jobs().values():
    if task in job["states"]:
        job["states"][task] = "PENDING"
        save(job)
'''


def install(root: Path) -> tuple[Path, Path]:
    """Write the fake commands into ``root/bin``; the state goes to ``root/state``."""
    bin_dir, state = root / "bin", root / "state"
    bin_dir.mkdir(parents=True)
    state.mkdir()
    for name, body in (("sbatch", SBATCH), ("sacct", SACCT), ("srun", SRUN),
                       ("scontrol", SCONTROL)):  # fmt: skip
        path = bin_dir / name
        path.write_text(f"#!{sys.executable}\n{_COMMON}\n{body}")
        path.chmod(0o755)
    return bin_dir, state


def env_for(bin_dir: Path, state: Path) -> dict[str, str]:
    """The environment variables that put the fake SLURM first."""
    return {"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "FAKE_SLURM_DIR": str(state)}


def jobs(state: Path) -> dict[int, dict[str, Any]]:
    """The recorded jobs, by id."""
    return {
        int(p.stem.split("_")[1]): json.loads(p.read_text()) for p in state.glob("job_*.json")
    }


_STATE_LOCK = threading.Lock()


def set_state(state: Path, task: str, value: str) -> None:
    """Mark a task (``1000_2``) with a Slurm state.

    The array's tasks run in threads: the read-modify-write holds a lock, and the file is
    replaced whole (written beside, then renamed), so a fake ``sacct`` never reads half of it.
    """
    jid = int(task.split("_")[0])
    with _STATE_LOCK:
        job = jobs(state)[jid]
        job["states"][task] = value
        path = state / f"job_{jid}.json"
        tmp = path.with_suffix(f".{threading.get_ident()}.tmp")
        tmp.write_text(json.dumps(job))
        os.replace(tmp, path)


def _expand(path: str, jid: int, index: int | None) -> str:
    return path.replace("%A", str(jid)).replace("%a", str(index)).replace("%j", str(jid))


def log_paths(state: Path, jid: int, index: int | None) -> tuple[Path, Path]:
    """The batch step's ``--output`` and ``--error`` files of a task."""
    opts = jobs(state)[jid]["options"]
    return Path(_expand(opts["output"], jid, index)), Path(_expand(opts["error"], jid, index))


def _run_one(state: Path, jid: int, index: int | None, env: dict[str, str]) -> int:
    task = str(jid) if index is None else f"{jid}_{index}"
    set_state(state, task, "RUNNING")
    script = state / f"script_{jid}.sh"
    script.write_text(jobs(state)[jid]["script"])
    out, err = log_paths(state, jid, index)
    slurm = {
        "SLURM_PROCID": "0", "SLURM_NTASKS": "1", "SLURM_LOCALID": "0", "SLURM_NODEID": "0",
        "SLURM_JOB_NUM_NODES": "1", "SLURM_JOB_NODELIST": socket.gethostname(),
        "OMP_NUM_THREADS": "1", "SLURM_JOB_ID": str(jid),
    }  # fmt: skip
    if index is not None:  # an array task: a job id of its own, the array's id and index
        slurm.update(SLURM_JOB_ID=str(jid * 100 + index), SLURM_ARRAY_JOB_ID=str(jid),
                     SLURM_ARRAY_TASK_ID=str(index))  # fmt: skip
    with out.open("a") as fo, err.open("a") as fe:
        rc = subprocess.call(["bash", str(script)], env={**env, **slurm}, stdout=fo, stderr=fe)
    after = jobs(state)[jid]["states"][task]
    if after == "RUNNING":  # not requeued by the job itself
        set_state(state, task, "COMPLETED" if rc == 0 else "FAILED")
    return rc


def run_tasks(
    state: Path, jid: int, indices: list[int] | list[None], env: dict[str, str]
) -> list[int]:
    """Run tasks of job ``jid`` (``[None]``: a job without array), at most its ``%N`` at
    once; their exit codes."""
    parallel = jobs(state)[jid]["parallelism"] or 1
    with ThreadPoolExecutor(parallel) as pool:
        return list(pool.map(lambda i: _run_one(state, jid, i, env), indices))


def script_option(script: str, key: str) -> str | None:
    """The value of ``#SBATCH --key=value`` in a script (None: absent)."""
    m = re.search(rf"^#SBATCH --{re.escape(key)}(?:=(.*))?$", script, re.M)
    if m is None:
        return None
    return m.group(1) if m.group(1) is not None else ""
