# The lidarseg HTTP service: `docker build -t lidarseg .` or `docker compose up --build`.
# Base pinned to Debian 12 (bookworm): plain `python:3.11-slim` follows Debian's newest release,
# and the system package names below are bookworm's (the same list as the Makefile).

# ---------------------------------------------------------------- build: the virtualenv
FROM python:3.11-slim-bookworm AS build
# A C compiler for the Cython kernels (app/pipeline/kernels); the runtime stage has none.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# Same path as in the runtime stage: a venv's scripts hard-code their interpreter path.
# pip >= 25.3 for --build-constraint (the image's own pip is older).
RUN python -m venv /opt/venv \
 && /opt/venv/bin/pip install --upgrade 'pip>=25.3'
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# Dependencies in their own layer (a placeholder package stands in for app/; it has no kernels,
# so setup.py compiles nothing yet), so editing app/ rebuilds only the last layer instead of
# downloading open3d and onnxruntime again.
# constraints.txt: the versions `make test` passed with (the Makefile installs the same); as
# the build constraint it also pins the setuptools and Cython that compile the kernels.
COPY pyproject.toml setup.py README.md constraints.txt ./
# The fit extra too: the admin endpoints (/calibrate/modes|fused|q) refit models in this image
# (the lidarseg-admin Deployment), and the fused fit needs scikit-learn, skl2onnx and onnx.
RUN mkdir app && touch app/__init__.py \
 && pip install -c constraints.txt --build-constraint constraints.txt '.[fit]' \
 && pip uninstall -y lidarseg \
 && rm -rf app build ./*.egg-info
COPY app/ app/
# Not editable, no test extra.
RUN pip install --no-deps --build-constraint constraints.txt . && pip check

# ---------------------------------------------------------------- runtime
FROM python:3.11-slim-bookworm AS runtime
# Shared libraries open3d needs at import time. Keep this list equal to the Makefile's
# SYSTEM_LIBS (tests/test_containers.py checks it): libOpen3D.so links libEGL.so.1 (libegl1),
# which none of the other three pulls in on a slim system.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libusb-1.0-0 libgl1 libgomp1 libegl1 \
 && rm -rf /var/lib/apt/lists/*
# Non-root user; it owns the store so the admin endpoints can publish versions.
RUN groupadd --gid 10001 lidarseg \
 && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin lidarseg \
 && mkdir -p /srv/model_store \
 && chown 10001:10001 /srv/model_store
COPY --from=build /opt/venv /opt/venv
# Pristine, root-owned copy of the default store: the entrypoint seeds an empty mounted store
# from it (the mount hides /srv/model_store's own copy).
COPY model_store/ /opt/lidarseg/default_store/
COPY deploy/entrypoint.py /opt/lidarseg/entrypoint.py
COPY --chown=10001:10001 model_store/ /srv/model_store/
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    LIDARSEG_STORE=/srv/model_store
USER 10001:10001
WORKDIR /opt/lidarseg
# Declared after the store is filled: build steps changing a VOLUME path afterwards are discarded.
# A fresh named volume mounted here is initialised from this content by the engine.
VOLUME ["/srv/model_store"]
EXPOSE 8000
# slim has no curl; urlopen raises (exit 1) on a refused connection or a non-2xx answer.
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
ENTRYPOINT ["python", "/opt/lidarseg/entrypoint.py"]
CMD ["lidarseg", "serve", "--host", "0.0.0.0", "--port", "8000", "--store", "/srv/model_store"]
