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
    # Beyond the paper, and off here: the lane prior (the cells that the extrapolated flow leaves out, near a
    # lane, start with the flow of driving the lane's way at 5 m/s). With follow_lanes on, paired over world
    # seeds 101-103 (600 steps, docs/ablation.md, fifth section): it buys EPE -0.79 (10%, 3 of 3 seeds) and
    # costs flow-grounded AUC 0.015 and soft IoU 0.012 (3 of 3). Off, as issue 29's margins over cv have EPE
    # to spare and not flow-grounded AUC; without it the model's EPE is above cv_follow's (8.14 against 7.42).
    lane_flow_prior: false
    # Beyond the paper: the extrapolated flow spread 8 cells around its boxes, not 16. Without the lane prior,
    # the same ablation: flow-grounded AUC +0.003 and soft IoU +0.006 (3 of 3), EPE not seen (+0.005 ± 0.150).
    flow_spread_cells: 8
    # Beyond the paper: that constant-velocity prediction follows the lanes (what cv_follow predicts). Paired over
    # world seeds 101-103 (600 steps, docs/ablation.md): EPE -1.44 (16%), observed soft IoU +0.045, flow-grounded
    # soft IoU +0.037 and AUC +0.042 on 3 of 3 seeds; occluded AUC -0.002.
    follow_lanes: true
    # Beyond the paper: the present skip also sees that prediction's occupancy at 0.7 and 1.3 times the current
    # speeds, averaged with it: where each vehicle may be if it slows down or speeds up. The same ablation:
    # observed AUC +0.005, soft IoU +0.003, flow-grounded AUC +0.002 on 3 of 3 seeds; EPE +0.030 (0.4%) on 3 of 3.
    speed_factors: [0.7, 1.0, 1.3]
    # Beyond the paper: when predicting, the occluded logits divided by 2 (not while training). On the same
    # weights, world seeds 101-103 (tools/occluded_temperature.py): flow-grounded AUC +0.015 with the lane
    # prior and +0.011 without it, soft IoU +0.002, occluded AUC +0.004 (3 of 3); no observed metric or EPE moves.
    occluded_temperature: 2.0
loss:
  # Beyond the paper: soft-IoU terms, and the flow term doubled against them. The flow-grounded one at
  # 1000: against 300, run beside it on demo world seeds 0 and 1, its soft IoU rose by 0.010 and 0.002
  # (cv's margin +0.052 -> +0.063 and +0.062 -> +0.064), observed soft IoU by 0.005 and 0.017, EPE within
  # 0.02 and flow-grounded AUC fell by 0.006. Two reruns of one config differ by up to 0.011, so it is a
  # lean, not a proof (docs/demo.md has every run).
  observed_iou_weight: 400
  trace_iou_weight: 1000
  flow_weight: 2
  # Beyond the paper: the trace's cross-entropy smoothed (losses.trace_bce), so that float rounding no longer
  # makes runs chaotic: 6 steps on 1 thread against 2 end 1.3e-5 apart, not 0.19. Paired over world seeds
  # 101-103 (600 steps, docs/ablation.md): flow-grounded soft IoU +0.007 on 3 of 3 seeds, EPE +0.011
  # (0.1%) on 3 of 3, the rest mixed within 0.002.
  trace_smoothing: 0.01
trainer:
  # Beyond the paper: a moving average of the weights, validated and evaluated (the same ablation:
  # flow-grounded soft IoU +0.005 on 3 of 3 seeds, EPE -0.013 on 2 of 3, the rest within 0.002).
  ema_decay: 0.99
