# Base of the as-written configs (womd/as_written/*, one per paper-row config of womd/):
# each row trained as the paper's text says wherever the text and the authors' code disagree. It extends
# ../womd.yaml (the code recipe), so that what is not below is the same in both recipes; every key below
# cites the paper and says what womd.yaml (the code) does instead. docs/recipes.md tables the switches.
extends: womd.yaml
name: womd_as_written
model:
  overrides:
    # The loss summed over "K: all classes" (ofmpnet.tex:286-288), WOD's vehicles, pedestrians and cyclists
    # (ofmpnet.tex:352): the model predicts each class's occupancy and flow and the loss sums each class's
    # terms, with the same lambdas; metrics, submissions and exports take the vehicles'. womd.yaml: vehicles
    # only, as the code (core/losses/loss.py:125-149 reads the vehicles' grids alone). The row configs'
    # model.overrides merge over this one (run_config._merge), so every row predicts the three.
    output_classes: [vehicles, pedestrians, cyclists]
data:
  # "15 epochs on 6 Tesla V100 with a batch size of 3" (ofmpnet.tex:388), read as 3 a GPU, 18 in all; the
  # global batch, divided by the number of processes (which must divide it). womd.yaml: 3 per device, as
  # the code's --batch_size beside a DistributedSampler (tools/train.py:152-159).
  batch_size: 18
  batch_size_scope: global
loss:
  # "per grid binary logistic cross-entropy" (ofmpnet.tex:253-257); womd.yaml: focal + BCE, as the code
  # (core/losses/loss.py:204-214, 235-245 with use_focal_loss, tools/train.py:137).
  occupancy_loss: bce
  # the flow's L1 weighted by the true occupancy O_t of all vehicles, standing ones too ("The weight
  # coefficient is O_k", ofmpnet.tex:267-270); womd.yaml: the cells with non-zero true flow (loss.py:306-317).
  flow_mask: true_occupancy
  # 1/(H W T_f) (ofmpnet.tex:284-288): a mean over all cells and waypoints (and scenes); womd.yaml: the
  # mean over the masked cells (loss.py:319-322).
  flow_average: grid
  # W_t = F_t o W_{t-1}, W_0 = O_0 (ofmpnet.tex:273-281); womd.yaml: each waypoint's true flow origin
  # warped on its own (loss.py:149, 164-171).
  trace: recursive
  # The lambdas: the paper gives none ("are coefficients", ofmpnet.tex:288), so these are a reconstruction:
  # the code's balance of the terms re-measured on the real WOMD sample. The occupancy and trace terms are
  # mean cross-entropies over cells in both recipes: the code's 1000 (tools/train.py:31-34) stands. The
  # grid average divides the flow's L1 by all cells, not by the ~2,500 of 65,536 a waypoint with true
  # flow: at a zero flow prediction on the sample, womd.yaml's flow term (mean, x2) is 26.2 times this
  # one's unweighted, so lambda_F = 2 x 26.2 = 52 keeps the code's balance (tests/test_losses.py pins it).
  observed_weight: 1000.0
  occluded_weight: 1000.0
  flow_weight: 52.0
  trace_weight: 1000.0
optimizer:
  name: adam             # "We use Adam optimizer" (ofmpnet.tex:387); womd.yaml: NAdam, as the code (tools/train.py:138)
