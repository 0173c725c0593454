# Deployments of skelgen4d for work pools and workers (the same ones flows/deployments.py builds
# for `skelgen4d serve`; tests/test_operations.py checks they agree).
#
#   export PREFECT_API_URL=http://127.0.0.1:4200/api          # a running server (skelgen4d server)
#   export SKELGEN4D_SOURCE=/data/zoo SKELGEN4D_DATA_ROOT=/data/skelgen4d-data   # absolute paths, as the worker sees them
#   prefect work-pool create skelgen4d-cpu --type process      # once
#   prefect deploy --all                                       # or: prefect deploy --name nightly
#   prefect worker start --pool skelgen4d-cpu                  # on every machine that should run them
#
# {{ $VAR }} is read from the environment of `prefect deploy`, not of the worker. The worker needs
# skelgen4d installed (pip install -c constraints.txt . ; the docker/ image has it): entrypoints are
# module paths, so no code is pulled or copied.
name: skelgen4d
prefect-version: 3.9.4

build: null
push: null
pull: []   # nothing to fetch: the package is installed where the worker runs

deployments:
  # Nightly dataset processing of the configured source (threads inside the worker's process).
  - name: nightly
    entrypoint: skelgen4d.flows.dataset.process_dataset
    description: Nightly dataset processing of the configured source
    tags: [skelgen4d, dataset]
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        slug: nightly-cron
    parameters:
      params:   # one DatasetRunParams: the UI shows it as a form, unset fields keep their defaults
        source: "{{ $SKELGEN4D_SOURCE }}"
        data_root: "{{ $SKELGEN4D_DATA_ROOT }}"
    work_pool:
      name: skelgen4d-cpu

  # The same flow with its tasks on a Dask cluster (docker compose --profile dask); on demand.
  - name: nightly-dask
    entrypoint: skelgen4d.flows.dataset.process_dataset
    description: Dataset processing of the configured source on a Dask cluster
    tags: [skelgen4d, dataset]
    parameters:
      params:
        source: "{{ $SKELGEN4D_SOURCE }}"
        data_root: "{{ $SKELGEN4D_DATA_ROOT }}"
        runner: dask
        dask_address: "{{ $SKELGEN4D_DASK_ADDRESS }}"
    work_pool:
      name: skelgen4d-cpu

  # Training, on a pool of GPU workers: uncomment once flows/train.py defines a flow named `train`
  # (build_deployments adds it by itself then).
  # - name: training
  #   entrypoint: skelgen4d.flows.train.train
  #   description: Training (started on demand)
  #   tags: [skelgen4d, training]
  #   work_pool:
  #     name: skelgen4d-gpu
