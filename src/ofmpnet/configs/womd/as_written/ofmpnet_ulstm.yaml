# Paper row "ULSTM", trained as the paper writes (../../womd_as_written.yaml). The code
# recipe's is ../ofmpnet_ulstm.yaml, with the same model (tests/test_train.py checks).
extends: ../../womd_as_written.yaml
name: womd_as_written_ofmpnet_ulstm
model:
  name: ofmpnet_ulstm
