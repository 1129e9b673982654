# Paper row "R2AttU", trained as the paper writes (../../womd_as_written.yaml). The code
# recipe's is ../ofmpnet_r2attu.yaml, with the same model (tests/test_train.py checks).
extends: ../../womd_as_written.yaml
name: womd_as_written_ofmpnet_r2attu
model:
  name: ofmpnet_r2attu
