# Relative paths resolve against the working directory (Hydra does not change it, version_base 1.3).
data_dir: data
output_dir: ${hydra:runtime.output_dir}
