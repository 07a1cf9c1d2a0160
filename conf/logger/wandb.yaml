# Weights & Biases through Lightning's WandbLogger (mtc.engine.logging.wandb_logger builds it).
# Offline by default: no account, no network; the run is written to <run>/wandb/offline-run-*/ and can
# be uploaded later with `wandb sync <that folder>`.
#   mtc-train logger=wandb                                    offline
#   mtc-train logger=wandb logger.wandb.mode=online           live (after `wandb login`)
#   mtc-train -m logger=wandb seed=0,1,2                      one run per job, grouped by sweep folder
wandb:
  _target_: mtc.engine.logging.wandb_logger
  save_dir: ${paths.output_dir}
  project: mtc
  mode: offline          # offline | online | disabled (wandb.init's mode; the environment is left alone)
  name: null             # null: the Hydra job's ("<job num>-<overrides>" in a multirun, the run folder's name otherwise)
  group: null            # null: the multirun's sweep folder name (none for a single run)
  job_type: ${cascade.name}
  log_model: false       # true uploads checkpoints as artifacts (online only)
