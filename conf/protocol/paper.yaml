# @package _global_
# The paper's protocol (§4.1): 5 trainings x 5 evaluations. Each training is a multirun job of its own
# seed; each is evaluated with 5 point-sampling seeds; the paper reports the best training (each
# averaged over its 5 evaluations) and the mean over all 25 evaluations.
#   mtc-train -m experiment=paper_table1 protocol=paper      (rows x 5 seeds)
# Without -m one training runs (seed 0) and is evaluated 5 times. A seed sweep on the command line
# (seed=0,1) replaces this one, as any command-line sweep of a key replaces the config's.
eval:
  seeds: [0, 1, 2, 3, 4]
hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4
