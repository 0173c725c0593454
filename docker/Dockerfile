# CPU image of skelgen4d: the CLI with the pinned dependencies.
#   docker build -f docker/Dockerfile -t skelgen4d .
#   docker run --rm -v "$PWD/data:/data" skelgen4d ingest /data/in --out /data/out
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    PREFECT_SERVER_ANALYTICS_ENABLED=false DO_NOT_TRACK=1 PREFECT_HOME=/var/lib/skelgen4d/prefect
WORKDIR /opt/skelgen4d
COPY pyproject.toml constraints.txt README.md ./
COPY skelgen4d ./skelgen4d
COPY data_schemas ./data_schemas
COPY models ./models
COPY tasks ./tasks
COPY flows ./flows
# torch from the CPU wheel index: the default PyPI wheel is the multi-GB CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
 && pip install -c constraints.txt .
ENTRYPOINT ["skelgen4d"]
CMD ["--help"]
