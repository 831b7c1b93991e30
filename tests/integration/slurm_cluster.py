"""A single-node SLURM cluster on localhost, started and stopped by a test.

It needs Debian's ``slurm-wlm`` and ``munge`` (``make test`` installs them) and root, as
``slurmd`` runs the jobs as the submitting user. The configuration, state and logs live in one
folder, with free ports. ``munged`` is the machine's own (started on its default socket when
it is not running) and ``slurmd`` runs "configless": inside a job, the executor plugin's
job step drops every ``SLURM_*`` variable, ``SLURM_CONF`` included, so ``srun`` there finds
the configuration only where ``slurmd`` caches it (``/run/slurm/conf``). Job accounting is
off (no ``slurmdbd``); the executor plugin is told to query job states with ``squeue``
instead of ``sacct``, and ``MinJobAge`` keeps finished jobs visible to ``squeue`` for that.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

BINARIES = ("munge", "munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo")
MUNGE_SOCKET = Path("/run/munge/munge.socket.2")
SYSTEM_CONF = Path("/etc/slurm/slurm.conf")


def why_not() -> str | None:
    """Why this machine cannot host the test cluster, or None if it can."""
    path = f"{os.environ.get('PATH', '')}{os.pathsep}/usr/sbin"
    missing = [b for b in BINARIES if shutil.which(b, path=path) is None]
    if missing:
        return f"no {', '.join(missing)}: `make test` installs slurm-wlm and munge"
    if os.geteuid() != 0:
        return "slurmd of the localhost cluster must run as root"
    if SYSTEM_CONF.exists():
        # jobs would read it instead of ours (see the module docstring)
        return f"this machine has its own SLURM configuration ({SYSTEM_CONF})"
    return None


def _free_ports(n: int) -> list[int]:
    """``n`` distinct free TCP ports on localhost (all bound at once, so never the same)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _mem_mb() -> int:
    """Memory the node offers: what the machine has, less 2 GB for the rest."""
    pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return max(1000, pages // 2**20 - 2000)


class LocalSlurm:
    """Start ``munged``, ``slurmctld`` and ``slurmd`` in ``root``; :meth:`stop` ends them.

    Parameters
    ----------
    root : Path
        An empty folder for the configuration, sockets, state and logs.
    cpus : int
        CPUs of the one node (partition ``debug``).
    """

    def __init__(self, root: Path, cpus: int = 2):
        self.root = Path(root)
        self.host = socket.gethostname().split(".")[0]
        self.cpus = cpus
        self.conf = self.root / "slurm.conf"
        self.env = dict(os.environ, SLURM_CONF=str(self.conf))
        self.env["PATH"] = f"{self.env.get('PATH', '')}{os.pathsep}/usr/sbin"
        self._pidfiles: list[Path] = []
        self._ctld_port, self._slurmd_port = _free_ports(2)

    def _write_conf(self) -> None:
        r = self.root
        for d in ("state", "spool", "run"):
            (r / d).mkdir(parents=True, exist_ok=True)
        self.conf.write_text(
            f"""ClusterName=zf3dtest
SlurmctldHost={self.host}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort={self._ctld_port}
SlurmdPort={self._slurmd_port}
AuthType=auth/munge
SlurmctldParameters=enable_configless
StateSaveLocation={r}/state
SlurmdSpoolDir={r}/spool
SlurmctldPidFile={r}/run/slurmctld.pid
SlurmdPidFile={r}/run/slurmd.pid
SlurmctldLogFile={r}/slurmctld.log
SlurmdLogFile={r}/slurmd.log
# no cgroups: the test may run inside a container
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
# no slurmdbd: states come from slurmctld, kept 10 min after a job ends for squeue
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MinJobAge=600
NodeName={self.host} NodeAddr=127.0.0.1 CPUs={self.cpus} RealMemory={_mem_mb()} State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
"""
        )

    def _run(self, *cmd: str) -> None:
        proc = subprocess.run(cmd, env=self.env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {proc.stderr.strip()}\n{self.logs()}")

    def start(self, timeout_s: float = 30.0) -> LocalSlurm:
        """Start the daemons and wait until the node is idle; returns ``self``."""
        self._write_conf()
        if subprocess.run(["munge", "-n"], capture_output=True).returncode != 0:
            # munged refuses to run as root; its key is Debian's /etc/munge/munge.key
            MUNGE_SOCKET.parent.mkdir(parents=True, exist_ok=True)
            shutil.chown(MUNGE_SOCKET.parent, "munge", "munge")
            self._run("runuser", "-u", "munge", "--", "munged")
            self._pidfiles.append(MUNGE_SOCKET.parent / "munged.pid")
        self._run("slurmctld", "-f", str(self.conf))
        self._pidfiles.append(self.root / "run" / "slurmctld.pid")
        self._run("slurmd", "--conf-server", f"127.0.0.1:{self._ctld_port}", "-N", self.host)
        self._pidfiles.append(self.root / "run" / "slurmd.pid")
        deadline = time.monotonic() + timeout_s
        state = ""
        while time.monotonic() < deadline:
            proc = subprocess.run(
                ["sinfo", "-h", "-o", "%T"], env=self.env, capture_output=True, text=True
            )
            state = proc.stdout.strip()
            if state == "idle":
                return self
            time.sleep(0.5)
        self.stop()
        raise RuntimeError(f"the SLURM node did not come up (state {state!r})\n{self.logs()}")

    def logs(self) -> str:
        """The tails of the daemons' logs, for failure messages."""
        out = []
        for p in (self.root / "slurmctld.log", self.root / "slurmd.log"):
            name = p.name
            if p.is_file():
                out.append(f"--- {name}\n" + "\n".join(p.read_text().splitlines()[-15:]))
        return "\n".join(out)

    def stop(self) -> None:
        """End the daemons this object started (slurmd, slurmctld, munged, in that order)."""
        for pidfile in reversed(self._pidfiles):
            try:
                os.kill(int(pidfile.read_text().split()[0]), signal.SIGTERM)
            except (OSError, ValueError, IndexError):
                continue
        self._pidfiles.clear()
        cache = Path("/run/slurm/conf")  # slurmd's link to its configuration cache
        if cache.is_symlink() and str(os.readlink(cache)).startswith(str(self.root)):
            cache.unlink()
