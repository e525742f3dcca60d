# Run directories: outputs/<task>/runs/<time>/ (single run), outputs/<task>/multiruns/<time>/<job num>/.
run:
  dir: ${paths.log_dir}/${task}/runs/${now:%Y-%m-%d}_${now:%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${task}/multiruns/${now:%Y-%m-%d}_${now:%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${task}.log
