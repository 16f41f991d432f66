"""What moving an upload over HTTP costs on this machine, with no service behind it.

A bare Starlette app (run by the same uvicorn) whose routes only read the request body,
or read it and SHA-256 it as content addressing must: the ceiling any upload handler
here can reach. ``bench/api.py`` prints it next to the upload figure.
"""

from __future__ import annotations

import hashlib

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route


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


async def healthz(request: Request) -> JSONResponse:
    return JSONResponse({"status": "ok"})


app = Starlette(
    routes=[
        Route("/healthz", healthz),
        Route("/read", read_body, methods=["POST"]),
        Route("/hash", read_and_hash, methods=["POST"]),
    ]
)
