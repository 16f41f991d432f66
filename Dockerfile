# The seagrass service image: API, workers and the migrate job all run from it
# (docker-compose.yml picks the command). CPU torch by default; the GPU worker is built
# with --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 (or another
# CUDA index that has the pinned versions).
FROM python:3.11-slim

# Pinned to pyproject.toml's torch/torchvision pins (tests/deploy checks they agree).
ARG TORCH_VERSION=2.14.1
ARG TORCHVISION_VERSION=0.29.1
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch first, from the PyTorch index: the largest layer, rebuilt only when the pins change.
RUN pip install --index-url "${TORCH_INDEX_URL}" \
        "torch==${TORCH_VERSION}" "torchvision==${TORCHVISION_VERSION}"

WORKDIR /opt/seagrass

# The other dependencies (the library's and the service extra's), read from
# pyproject.toml, so code edits do not reinstall them.
COPY pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\n'.join(p['dependencies'] + p['optional-dependencies']['service']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

# Editable install: migrations/ and frontend/ are found next to app/ (app.migrate,
# app.main look for them there), so the source tree stays the installed package.
COPY README.md alembic.ini ./
COPY app ./app
COPY worker ./worker
COPY ml ./ml
COPY migrations ./migrations
COPY frontend ./frontend
RUN pip install --no-deps -e ".[service]" && python -c "import app.main, worker, ml"

# Files (uploads, models, exports, installed weights, the kept secret key) live on a
# volume at /data.
RUN useradd --create-home --uid 1000 seagrass \
    && mkdir -p /data/files \
    && chown -R seagrass:seagrass /data
USER seagrass
VOLUME ["/data"]
ENV SEAGRASS_DATA_DIR=/data \
    SEAGRASS_STORAGE_DIR=/data/files \
    SEAGRASS_HOST=0.0.0.0 \
    SEAGRASS_PORT=8000

EXPOSE 8000
# Meaningful for the api service; the workers' compose entries turn it off.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=5 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]

CMD ["seagrass", "serve", "--host", "0.0.0.0", "--port", "8000"]
