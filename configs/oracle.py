"""The oracle rung of the diagnostic ladder at the smallest scale that shows it: the quickstart's
policy given the target's true grasp point and yaw as a privileged token, 50 demos, 12 basic
trials on held-out seeds.

    python -m posa_jax.quickstart --config configs/oracle.py --workdir runs/oracle

About 6 minutes on 2 cores (1.5 to generate, 3.5 to train, 1.5 to evaluate). No perception is
asked of it: the anchor maps, keypoints and the grasp head are off and the token carries where
to grasp. So it grasps only if the flow transformer, the end-effector actions, their per-step
normalisation, the IK execution and the closed-loop evaluation all work. tests/test_oracle.py
runs it (opt-in: POSA_SLOW_TESTS=1) and asks for half of the trials.
"""

import os

from posa_jax.config import load_config_file


def get_config():
    c = load_config_file(os.path.join(os.path.dirname(__file__), "quickstart.py"))
    c.generate.demos_per_cell = 1      # bread and carrot x 25 cells: 50 demos
    c.data.dir = "runs/oracle/data"
    m = c.model
    m.oracle = True                    # the grasp point and (oracle_yaw) its yaw, privileged
    m.grasp_head = False               # nothing to read off the images ...
    m.grasp_teacher = False
    m.keypoints = False
    m.keypoints_3d = False
    c.loss.keypoint_weight = 0.0
    c.train.num_epochs = 16.0          # 8,582 updates at batch 8: 11/12; 9 epochs gave 6/12
    c.eval.trials = 6                  # per object: 12 episodes
    c.eval.videos = 0
    return c
