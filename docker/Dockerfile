# Image of skelgen4d: the CLI, the Prefect flows and a worker, with the pinned dependencies.
#   docker build -f docker/Dockerfile -t skelgen4d:cpu .                          # CPU (default)
#   docker build -f docker/Dockerfile --build-arg VARIANT=cuda -t skelgen4d:cuda .   # NVIDIA GPUs
#   docker run --rm -v "$PWD/data:/data" skelgen4d:cpu ingest /data/in --out /data/out
#   docker run --rm --gpus all skelgen4d:cuda fit /data/x.glb --solver adam-paper --device cuda
# docker/compose.yaml runs it as Prefect server, workers and Dask cluster (docker/README.md).
#
# Both variants share this Python base; they differ only in the torch wheel. The CUDA wheels
# carry the CUDA runtime libraries (nvidia-* wheels), so the host needs just the NVIDIA driver and
# the NVIDIA Container Toolkit (`docker run --gpus all`), not a CUDA base image.
FROM python:3.11-slim
ARG VARIANT=cpu
# Index for torch: default per variant (CPU wheels; PyPI's Linux build, which is the CUDA one).
# Pick another CUDA build with e.g. --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128
ARG TORCH_INDEX=
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1 PREFECT_HOME=/var/lib/skelgen4d/prefect \
    SKELGEN4D_VARIANT=${VARIANT}
WORKDIR /opt/skelgen4d
COPY pyproject.toml constraints.txt README.md prefect.yaml ./
COPY skelgen4d ./skelgen4d
COPY data_schemas ./data_schemas
COPY models ./models
COPY tasks ./tasks
COPY flows ./flows
# torch first from its index (the default PyPI wheel on the CPU variant would be the multi-GB CUDA
# build); then the package with the exact pins, and prefect-dask for the Dask runner/workers. The
# last step compiles the fitting kernels into numba's on-disk cache, once, not in every container.
RUN set -eu; \
    case "$VARIANT" in \
      cpu) index="${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}" ;; \
      cuda) index="${TORCH_INDEX:-https://pypi.org/simple}" ;; \
      *) echo "VARIANT must be cpu or cuda, not '$VARIANT'" >&2; exit 1 ;; \
    esac; \
    pip install --index-url "$index" torch==2.13.0; \
    pip install -c constraints.txt . prefect-dask; \
    python -c "import torch, prefect_dask, skelgen4d.flows.dataset; print('torch', torch.__version__, 'CUDA', torch.version.cuda)"; \
    if [ "$VARIANT" = cuda ]; then python -c "import torch, sys; sys.exit(torch.version.cuda is None)"; fi; \
    python -c "import numpy as np; from skelgen4d.models import fitting as F; n = 8; F.fit(F.FitProblem(np.zeros((2, n, 3)), np.random.rand(n, 3), np.array([-1]), np.eye(4)[None], np.zeros((n, 1), int), np.ones((n, 1))))"
ENTRYPOINT ["skelgen4d"]
CMD ["--help"]
