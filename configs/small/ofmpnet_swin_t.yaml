# ofmpnet_swin_t (small preset, simulated data, 2-core CPU): the model `make demo` trains.
extends: ../small.yaml
name: small_ofmpnet_swin_t
model:
  name: ofmpnet_swin_t
  overrides:
    # Beyond the paper (see README, "Models"): the present at full resolution into the observed logits,
    # and the present extrapolated at constant velocity, so that the network starts as the
    # constant-velocity prediction and learns its residual.
    present_skip: true
    extrapolated_skip: true
loss:
  # Beyond the paper: soft-IoU terms, and the flow term doubled against them. The flow-grounded one at
  # 300, not 100: on demo world seed 0 that took its soft IoU from 0.6154 to 0.6277 (cv 0.5724), the
  # other metrics within 0.007 (docs/demo.md has every run).
  observed_iou_weight: 400
  trace_iou_weight: 300
  flow_weight: 2
