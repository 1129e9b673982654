# Paper row "LSTM" (ofmpnet.tex:436): the Swin-T pipeline whose decoder blocks at strides 16 and 8 are
# ConvLSTMs rolled out over the 8 waypoints, the stride-8 and stride-4 Swin skips added after them, no
# waypoint-mixing 3D convs. The paper's "decoder considers the use of both convolutional modules and
# recurrent blocks" (ofmpnet.tex:42), "SWIN transformer ... with LSTM" (ofmpnet.tex:81) and its figure
# "OFMPNet-Swin/LSTM" with "Shared conv-2D / LSTM" decoder blocks; our reconstruction (docs/fidelity.md).
extends: ../womd.yaml
name: womd_ofmpnet_lstm
model:
  name: ofmpnet_lstm
