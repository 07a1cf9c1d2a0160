# Where things live. The root is the directory mtc-train was started in (or $MTC_ROOT), made absolute
# so that a checkpoint's stored configuration still finds its data from any other directory.
root_dir: ${mtc_root:}   # mtc.engine.resolvers.run_root
data_dir: ${paths.root_dir}/data
log_dir: ${paths.root_dir}/outputs
output_dir: ${hydra:runtime.output_dir}
