# Paper row "Swin-T-WL": Swin-T trained with the time-weighted flow loss (WL), w_k = k as the original's
# (k+1) for k from 0 (core/losses/loss.py:162). losses.py normalises the weights to mean 1, a factor
# 4.5 out of the formula; with the original's doubled L1 (x2) the flow weight is 9.
extends: ../womd.yaml
name: womd_ofmpnet_swin_t_wl
model:
  name: ofmpnet_swin_t
loss:
  time_weighting: linear
  flow_weight: 9.0
