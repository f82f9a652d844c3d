"""PostgreSQL clusters of our own on this machine, made with Debian's tools (postgresql-common): a primary, and a
hot standby streaming from a primary (``pg_basebackup -R``). For the topology script and tests; a production
deployment makes its standby its own way (docs/DEPLOY.md).

Clusters listen on localhost with trust authentication (replication included) and belong to the ``postgres``
user; making them needs root or the postgres user.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from urbansg.core.errors import ConfigError

TOOLS = ("pg_createcluster", "pg_ctlcluster", "pg_dropcluster", "pg_lsclusters", "pg_basebackup")


@dataclass(frozen=True)
class Cluster:
    version: str
    name: str
    port: int

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://postgres@127.0.0.1:{self.port}/{database}"

    @property
    def data_dir(self) -> Path:
        return Path(f"/var/lib/postgresql/{self.version}/{self.name}")


def _require_tools() -> None:
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        raise ConfigError(f"making PostgreSQL clusters needs Debian's postgresql-common and the server "
                          f"({', '.join(missing)} not found): apt-get install postgresql")
    if os.geteuid() != 0 and _whoami() != "postgres":
        raise ConfigError("making PostgreSQL clusters needs root or the postgres user")


def _whoami() -> str:
    import pwd

    return pwd.getpwuid(os.geteuid()).pw_name


def _as_postgres(argv: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *argv] if os.geteuid() == 0 else argv


def _run(argv: list[str], what: str) -> str:
    done = subprocess.run(argv, capture_output=True, text=True)
    if done.returncode != 0:
        detail = (done.stderr.strip() or done.stdout.strip()).splitlines()
        raise ConfigError(f"{what} failed: {detail[-1] if detail else f'exit status {done.returncode}'}")
    return done.stdout


def major_version() -> str:
    """The major version of the installed server (the newest, when several are)."""
    _require_tools()
    versions = sorted((p.name for p in Path("/usr/lib/postgresql").iterdir() if (p / "bin" / "postgres").exists()),
                      key=lambda v: int(v.split(".")[0]))
    if not versions:
        raise ConfigError("no PostgreSQL server under /usr/lib/postgresql: apt-get install postgresql")
    return versions[-1]


def create_primary(name: str, port: int, databases: tuple[str, ...] = ()) -> Cluster:
    """A new cluster, started, with ``databases`` created in it."""
    cluster = Cluster(major_version(), name, port)
    _run(["pg_createcluster", cluster.version, name, "-p", str(port), "--start", "--", "--auth=trust"],
         f"pg_createcluster {name}")
    for database in databases:
        _run(["psql", "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "-qc", f'CREATE DATABASE "{database}"'],
             f"creating database {database}")
    return cluster


def create_standby(name: str, port: int, primary_url: str) -> Cluster:
    """A new cluster that streams from the server of ``primary_url`` as a hot standby, started. The primary must
    allow replication connections from here (pg_hba.conf: ``host replication all 127.0.0.1/32 ...``)."""
    source = urlsplit(primary_url.replace("postgresql+psycopg://", "postgresql://"))
    cluster = Cluster(major_version(), name, port)
    _run(["pg_createcluster", cluster.version, name, "-p", str(port), "--", "--auth=trust"], f"pg_createcluster {name}")
    try:
        for child in cluster.data_dir.iterdir():  # the base backup replaces the fresh cluster's files
            shutil.rmtree(child) if child.is_dir() else child.unlink()
        _run(_as_postgres(["pg_basebackup", "-h", source.hostname or "127.0.0.1", "-p", str(source.port or 5432),
                           "-U", source.username or "postgres", "-D", str(cluster.data_dir), "-R", "-X", "stream",
                           "-c", "fast"]),
             f"pg_basebackup from {source.hostname}:{source.port or 5432} (replication must be allowed there)")
        _run(["pg_ctlcluster", cluster.version, name, "start"], f"starting the standby {name}")
    except BaseException:
        drop(cluster)
        raise
    return cluster


def drop(cluster: Cluster) -> None:
    """Stop and remove the cluster (its data and configuration); no error when it is gone already."""
    subprocess.run(["pg_dropcluster", "--stop", cluster.version, cluster.name], capture_output=True)


def exists(cluster: Cluster) -> bool:
    return Path(f"/etc/postgresql/{cluster.version}/{cluster.name}").exists()
