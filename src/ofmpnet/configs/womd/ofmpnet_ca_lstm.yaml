# Paper row "CA-LSTM" (ofmpnet.tex:437), "model with LSTM-based Cross Attention module" (ofmpnet.tex:453):
# ofmpnet_lstm (ConvLSTM decoder over the waypoints) with an LSTM over the waypoints inside the
# per-waypoint cross-attention (our reconstruction; docs/fidelity.md).
extends: ../womd.yaml
name: womd_ofmpnet_ca_lstm
model:
  name: ofmpnet_ca_lstm
