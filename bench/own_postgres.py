"""A PostgreSQL server of its own for fault tests and benches: started, stopped
and started again with pg_ctl, beside any other (the session's pgserver included).

``pgserver.get_server`` shares one socket folder and port per machine, so a
second one cannot run beside the tests' session server, and stopping that one
breaks every other test's connection. This one has its own data folder, socket
folder and port.
"""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path


class OwnPostgres:
    """A PostgreSQL server that only its test uses, started and stopped with pg_ctl.

    pgserver's binaries, run as its system user when the tests run as root (as
    pgserver does: postgres refuses root); Unix socket only, in a folder of its own.
    """

    def __init__(self, port: int = 5439):
        import pgserver

        self._pgserver = pgserver
        self.user = None
        if os.geteuid() == 0:
            from pgserver.utils import ensure_user_exists

            self.user = "pgserver"
            ensure_user_exists(self.user)
        # short paths: a socket's path is limited to about 100 characters
        self.folder = Path(tempfile.mkdtemp(prefix="tuner-pg-", dir="/tmp"))
        self.folder.chmod(0o755)
        self.pgdata, self.sockets = self.folder / "data", self.folder / "s"
        self.pgdata.mkdir(mode=0o700)
        self.sockets.mkdir(mode=0o777)
        self.sockets.chmod(0o777)
        if self.user is not None:
            entry = pwd.getpwnam(self.user)
            os.chown(self.pgdata, entry.pw_uid, entry.pw_gid)
        self.port = port
        pgserver.initdb(["--auth=trust", "--auth-local=trust", "--encoding=utf8", "-U", "postgres"],
                        pgdata=self.pgdata, user=self.user)
        self.start()

    def start(self) -> None:
        self._pgserver.pg_ctl(["-w", "-o", '-h ""', "-o", f"-k {self.sockets}", "-o",
                               f"-p {self.port}", "-l", str(self.pgdata / "log"), "start"],
                              pgdata=self.pgdata, user=self.user, timeout=60)

    def stop(self) -> None:
        self._pgserver.pg_ctl(["-w", "-m", "fast", "stop"], pgdata=self.pgdata, user=self.user,
                              timeout=60)

    def new_database(self) -> str:
        name = f"t_{uuid.uuid4().hex[:12]}"
        self._pgserver.psql(["-h", str(self.sockets), "-p", str(self.port), "-U", "postgres",
                             "-c", f"CREATE DATABASE {name};"])
        return f"postgresql+psycopg://postgres@/{name}?host={self.sockets}&port={self.port}"

    def remove(self) -> None:
        try:
            self.stop()
        except subprocess.CalledProcessError:   # already stopped
            pass
        shutil.rmtree(self.folder, ignore_errors=True)
