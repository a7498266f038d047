# Prefect deployment of the dataset sweep (consistentex.flows.sweep.texture_sweep).
# Deploy from the repository root:  prefect --no-prompt deploy --prefect-file deployments/prefect.yaml --all
# How to run a server, a worker and a Dask cluster for it: deployments/README.md.
name: consistentex
prefect-version: 3.4.0

build: null
push: null
# The flow is imported from the installed package (pip install -e . or a wheel), so no code is
# pulled: with no pull steps, `prefect deploy` records the folder it ran in as the flow run's
# working directory (the repository root). The sweep writes only under `out`.
pull: null

deployments:
  - name: texture-sweep
    description: >-
      Texture every case of a manifest with every method, cases in parallel on Dask, resumable
      (finished cases are skipped on every run), summary.csv / summary.html and a table artifact.
    entrypoint: consistentex.flows.sweep.texture_sweep
    tags: [consistentex, sweep]
    parameters:
      manifest: /srv/consistentex/evalset/manifest.csv   # CSV or YAML; paths inside its folder
      out: /srv/consistentex/sweeps/nightly               # DIR/<id>/<method>/, DIR/summary.*
      methods: [all]                                      # the paper's table: baselines, full, ablations
      sets: ["rig.width=256", "rig.height=256"]
      workers: 2                                          # local Dask cluster of the flow run...
      dask_address: null                                  # ...or an existing one: tcp://scheduler:8786
    work_pool:
      name: consistentex-process
      work_queue_name: default
      job_variables:
        env:
          PREFECT_RESULTS_PERSIST_BY_DEFAULT: "false"
          OMP_NUM_THREADS: "1"
          OPENBLAS_NUM_THREADS: "1"
          MKL_NUM_THREADS: "1"
          PYOPENGL_PLATFORM: egl
    # One sweep at a time: a second run of the same folder would wait on its lock anyway.
    concurrency_limit: 1
    schedules:
      - cron: "0 2 * * *"     # nightly at 02:00; inactive until you turn it on
        timezone: UTC
        active: false
