"""What moving an upload over HTTP costs on this machine, with no service behind it.

A bare Starlette app (run by the same uvicorn) whose routes only read the request body,
read it and SHA-256 it as content addressing must, or receive it as the upload does
(multipart-parsed on the event loop as it arrives, each file's pieces collected) and
do nothing with the files: the ceilings any upload handler here can reach, the last
one being the upload without checking, storing or recording.
``bench/api.py`` prints them next to the upload figure. The process keeps freed heap
memory as the service's does (app.memory) unless ``SEAGRASS_BENCH_GLIBC_DEFAULTS=1``,
which bench/heap_padding.py sets to measure what that padding saves.
"""

from __future__ import annotations

import hashlib
import os

from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route

from app.memory import retain_freed_memory


async def read_body(request: Request) -> JSONResponse:
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
    return JSONResponse({"bytes": size})


async def read_and_hash(request: Request) -> JSONResponse:
    digest = hashlib.sha256()
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        digest.update(chunk)
    return JSONResponse({"bytes": size, "sha256": digest.hexdigest()})


async def receive_and_parse(request: Request) -> JSONResponse:
    _, options = parse_options_header(request.headers.get("content-type", ""))
    files: list[list[memoryview]] = []
    parser = MultipartParser(
        options[b"boundary"],
        {
            "on_part_begin": lambda: files.append([]),
            "on_part_data": lambda data, start, end: files[-1].append(memoryview(data)[start:end]),
        },
    )
    async for piece in request.stream():
        parser.write(piece)
    parser.finalize()
    return JSONResponse({"files": len(files)})


async def healthz(request: Request) -> JSONResponse:
    return JSONResponse({"status": "ok"})


# The same heap padding as the service's process (see app.memory).
if os.environ.get("SEAGRASS_BENCH_GLIBC_DEFAULTS") != "1":
    retain_freed_memory()
app = Starlette(
    routes=[
        Route("/healthz", healthz),
        Route("/read", read_body, methods=["POST"]),
        Route("/hash", read_and_hash, methods=["POST"]),
        Route("/parse", receive_and_parse, methods=["POST"]),
    ]
)
