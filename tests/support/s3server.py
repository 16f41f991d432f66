"""A real S3 HTTP server for tests and benchmarks: moto's server mode, started as its own
process on an address the caller picks (loopback by default), with a fresh bucket.

The code under test only ever sees an endpoint URL and credentials, as it would with
AWS or MinIO."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import boto3

ACCESS_KEY = "seagrass-test"
SECRET_KEY = "seagrass-test-secret"
REGION = "us-east-1"


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def server_argv(host: str, port: int) -> list[str]:
    """The command that runs the server (for callers that start it themselves)."""
    moto_server = Path(sys.executable).with_name("moto_server")
    return [str(moto_server), "-H", host, "-p", str(port)]


def client_for(endpoint: str) -> Any:
    return boto3.session.Session().client(
        "s3",
        endpoint_url=endpoint,
        region_name=REGION,
        aws_access_key_id=ACCESS_KEY,
        aws_secret_access_key=SECRET_KEY,
    )


def wait_until_up(endpoint: str, timeout_s: float = 30.0, process: Any = None) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=2):
                return
        except OSError:
            if process is not None and process.poll() is not None:
                raise RuntimeError(f"the S3 server exited with {process.returncode}") from None
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@dataclass
class S3Server:
    endpoint: str
    process: subprocess.Popen[bytes]
    log: IO[bytes]

    def client(self) -> Any:
        return client_for(self.endpoint)

    def make_bucket(self, name: str) -> str:
        self.client().create_bucket(Bucket=name)
        return name

    def env(self, bucket: str, prefix: str = "seagrass") -> dict[str, str]:
        """SEAGRASS_* settings pointing a process at ``bucket`` on this server."""
        return {
            "SEAGRASS_STORAGE_URL": f"s3://{bucket}/{prefix}",
            "SEAGRASS_S3_ENDPOINT_URL": self.endpoint,
            "SEAGRASS_S3_REGION": REGION,
            "SEAGRASS_S3_ACCESS_KEY_ID": ACCESS_KEY,
            "SEAGRASS_S3_SECRET_ACCESS_KEY": SECRET_KEY,
        }

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)
        self.log.close()


def start_server(log_path: Path, host: str = "127.0.0.1") -> S3Server:
    port = free_port(host)
    log = log_path.open("wb")
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    process = subprocess.Popen(
        server_argv(host, port), stdout=log, stderr=subprocess.STDOUT, env=env
    )
    endpoint = f"http://{host}:{port}"
    try:
        wait_until_up(endpoint, process=process)
    except BaseException:
        process.kill()
        process.wait(timeout=10)
        log.close()
        raise
    return S3Server(endpoint=endpoint, process=process, log=log)
