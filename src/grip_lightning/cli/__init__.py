"""The ``grip`` command: argparse verbs (``main``, ``commands``) and LightningCLI's
``fit|validate|test`` (``grip_lightning.train.cli``), spelt alike (``dialect``)."""
