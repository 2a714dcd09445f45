"""Train the c2f-jax networks: stage 1 (encoder + overlap head), stage 2 (descriptor head),
stage 3 (overlap head re-fitted on the final encoder).

python train.py --config=configs/small.py --workdir=.cache/runs/small [--config.stage1.lr=3e-4]
python train.py --workdir=.cache/runs/small        # resume with the recorded config
python train.py --workdir=.cache/runs/small --export_only   # best weights -> export_dir
python train.py --workdir=.cache/runs/small --export_only --export_which=latest  # last step
"""

from absl import app, flags, logging
from ml_collections import config_flags

FLAGS = flags.FLAGS
flags.DEFINE_string(
    "workdir", None, "Run folder: checkpoints, metrics.jsonl, curves.png.", required=True
)
flags.DEFINE_bool("export_only", False, "Only export the run's checkpoint (to its export_dir).")
flags.DEFINE_enum(
    "export_which",
    "best",
    ["best", "latest"],
    "--export_only: the best-by-validation checkpoint or the last saved step.",
)
config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py).", lock_config=True
)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.WARNING)  # orbax is chatty at INFO
    from c2f_jax.training.loop import export_run, train_and_evaluate
    from c2f_jax.training.run_config import load_recorded_config

    if FLAGS.export_only:
        print(f"exported to {export_run(FLAGS.workdir, which=FLAGS.export_which)}")
        return
    config = FLAGS.config if FLAGS.config is not None else load_recorded_config(FLAGS.workdir)
    train_and_evaluate(config, FLAGS.workdir)


if __name__ == "__main__":
    app.run(main)
