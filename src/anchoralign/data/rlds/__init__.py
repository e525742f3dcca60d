"""RLDS (TFDS-prepared TFRecord) datasets, read without TensorFlow.

Why no TensorFlow. We read OpenVLA's LIBERO RLDS sets (``libero_*_no_noops``) directly: TFRecord
framing with both masked-CRC32C checks (``tfrecord.py``), the ``tf.train.Example`` message declared as
a protobuf descriptor at import time (``example.py``, no generated code, no protoc), TFDS's
``features.json`` for shapes, dtypes and per-feature encodings (``features.py``), and Pillow for the
JPEG frames. The alternative, ``tensorflow-datasets`` as the ``rlds`` extra, puts a second tensor
framework (several hundred MB, tied to particular Python/protobuf/NumPy versions: dlimp and openpi pin
TF 2.15) next to torch in every training process, runs its own thread pools inside DataLoader workers
on a 2-core laptop, and hands back tf.Tensors we would convert anyway. The format itself is small and
stable: one ``Example`` per episode, step values stacked under "/"-joined keys. Reading it ourselves
takes four small modules, stays fork-safe (file handles open lazily per process), gives random access
by episode through a cached per-shard offset index, and checks every CRC, which the lightweight
``tfrecord`` PyPI package skips (it also changes the type of 1-element bytes lists and strips trailing
NULs from raw buffers). The ``rlds`` extra stays in ``pyproject.toml`` for cross-checking only:
``tests/test_rlds.py`` compares our reader with ``tfds.builder_from_directory`` when it is installed.
Train on the RLDS set directly (``data=rlds_libero data.root=PATH``) or convert it once to LeRobot v3
(``python -m anchoralign.data.rlds.convert src=PATH out=PATH``) and use ``data=lerobot``.

Modules: ``tfrecord`` (framing, CRCs, writer, offset index), ``example`` (the proto), ``features``
(features.json and decoding), ``reader`` (``RLDSEpisodeSource``, LIBERO conventions), ``convert``
(RLDS → LeRobot v3 CLI), ``fixtures`` (a tiny LIBERO-like builder dir), ``bench`` (reader throughput).
"""
