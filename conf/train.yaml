# mtc-train: compose one run from one choice per concern. Every group is a folder of conf/.
#   mtc-train cascade=3d proposer=votenet_small trainer.max_steps=5
#   mtc-train cascade=2d painter/backbone=resnet50
#   mtc-train experiment=sunrgbd_paper_3d data.root=/data/sunrgbd_trainval
# Every stage group is composed; the cascade builds the stages it lists (cascade.stages) and, coming
# after them, sets how they connect.
# recipe comes after trainer and data because it sets some of their keys (epochs, clipping, batch;
# the CPU recipes also halve the synthetic images, so on real data mtc-train warns of them).
# _self_ comes early so that the groups after it (protocol, experiment) can change this file's keys
# (eval.seeds, eval.variants, table); protocol comes before experiment so a preset can refine it.
#   mtc-train -m experiment=synthetic_table1 protocol=paper   (conf/experiment/README.md)
defaults:
  - train_schema
  - _self_
  - data: synthetic
  - painter: deeplab_small
  - proposer: votenet_small
  - seg3dto2d: deeplab_small
  - refiner: pointnet_small
  - cascade: 2d3d2d3d
  - trainer: default
  - logger: csv
  - callbacks: default
  - paths: default
  - hydra: default
  - recipe: laptop
  - protocol: quick
  - experiment: null

task_name: train
seed: 0
# With trainer.deterministic=true PyTorch also fills every new tensor with NaN
# (torch.utils.deterministic.fill_uninitialized_memory), so that a kernel reading memory it never wrote
# still repeats: what deterministic mode costs (3d3d on CPU: training 0.89x, inference 0.82x of the
# default; docs/benchmarks.md). mtc's steps read none (tests/test_determinism.py): false gives the
# same bits without that cost.
fill_uninitialized_memory: true
# Resume: a checkpoint path, or "last" for the newest last.ckpt of this run's folder.
ckpt_path: null
# Evaluate the final model with the paper's protocol (K point-sampling seeds) after training.
evaluate: true
eval:
  seeds: [0, 1, 2]       # point-sampling seeds (the protocol group sets them: quick 3, paper 5)
  iou_thresholds: null   # null = 0.25:0.95:0.05 (the paper's mAP)
  pictures: 4            # validation scenes drawn with every 2D head next to the GT (evaluation/pictures/)
  # The first seed's boxes of every 3D stage in every scene, with the ground truth, into
  # evaluation/detections.npz (mtc.evaluation.saved_detections: load_detections(path).evaluate()
  # recomputes the table's AP from it); false: not written.
  detections: true
  # Also measure the trained model on its own training scenes, loaded as the validation scenes are
  # (eval mode, no augmentation, the first seed), into evaluation/train_split/: the "train" side of
  # Table 2's 2D gap. mtc-report reads it where every training of a setting has it, and otherwise
  # the last epoch's training batches (augmented, train mode, fusion dropout on). A finished run gets it
  # from mtc-eval <run>/checkpoints/last.ckpt eval.split=train eval.seeds=[0] eval.output_dir=<run>/evaluation/train_split
  train_split: false
  # Inference-time ablations on the trained weights, after the base evaluation, no retraining:
  # name -> overrides, e.g. {points_1024: [refiner.eval_points_per_roi=1024]}; each writes its
  # report to evaluation/variants/<name>/ (+ overrides.json). On the command line each override is
  # quoted, for Hydra's grammar: "+eval.variants.points_1024=['refiner.eval_points_per_roi=1024']".
  variants: {}
# The paper's Fig. 4 after training (mtc-eval takes the same keys): per validation scene one PNG,
# every stage's prediction in cascade order then the GT, and a PLY of the points coloured by the
# predicted boxes with their wireframes (evaluation/figures/).
viz:
  num_scenes: 4
  ply: true              # the PLY beside each PNG (open3d); false: the PNGs only
  # Detections drawn: score >= this. null: each 3D stage's own threshold, its best-F1 operating point
  # on the validation split (figures/operating_points.json): the Refiner's scores (x its IoU
  # estimate) run lower than the Proposer's, and one fixed number would draw one of them empty.
  score_threshold: null
# A painted cascade (2d3d2d3d, 2d3d_x3) trains its Painter first, as a run of its own in <run>/painter/
# (mtc.engine.pointpainting): keys given here replace the cascade's for that run, e.g.
#   painter_run: {trainer: {max_epochs: 10}, recipe: {scheduler: {milestones: [7, 9]}}}
# On the command line with a leading + (the node is empty, so its keys are new to Hydra's struct check):
#   mtc-train +painter_run.trainer.max_epochs=10    or    mtc-train '+painter_run={trainer:{max_epochs:10}}'
painter_run: {}
# The paper-table row this run is (set by the conf/experiment presets; read by reports).
table:
  name: null
  row: null
  base: null             # label of the base evaluation; null: the row itself
# Every job writes <output_dir>/status.json (running / completed / failed); a multirun logs each
# failed job and lists them in <sweep dir>/failures.json, and the other jobs still run. A multirun
# that the SLURM launcher cannot submit as asked (jobs of other GPU or node counts) is refused first.
hydra:
  callbacks:
    sweep_failures:
      _target_: mtc.engine.job_status.SweepFailures
    resource_sweeps:
      _target_: mtc.engine.sweep_checks.ResourceSweeps
    # Every job's settings are checked before the first is launched (mtc.engine.sweep_checks).
    sweep_preflight:
      _target_: mtc.engine.sweep_checks.SweepPreflight
