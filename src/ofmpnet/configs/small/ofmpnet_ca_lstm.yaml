# ofmpnet_ca_lstm (small preset, simulated data, 2-core CPU): the paper's "CA-LSTM" row (ofmpnet.tex:437,
# 453), ofmpnet_lstm with an LSTM-based cross-attention.
extends: ../small.yaml
name: small_ofmpnet_ca_lstm
model:
  name: ofmpnet_ca_lstm
