# Run directories: outputs/<task>/runs/<time>/ (single run), outputs/<task>/multiruns/<time>/<job num>/.
run:
  dir: ${paths.log_dir}/${task}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  # relative to the launch directory (= paths.log_dir's root; jobs do not chdir): the sweeper resolves this
  # before any job runs, when ${hydra:runtime.cwd} (paths.root_dir) cannot be resolved yet
  dir: outputs/${task}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${task}.log
