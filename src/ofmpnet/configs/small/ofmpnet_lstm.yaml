# ofmpnet_lstm (small preset, simulated data, 2-core CPU): the paper's "LSTM" row (ofmpnet.tex:436),
# Swin-T with ConvLSTM decoder blocks over the waypoints at strides 16 and 8 (ofmpnet.tex:42, 81).
extends: ../small.yaml
name: small_ofmpnet_lstm
model:
  name: ofmpnet_lstm
