# How policy rollouts run: shared by eval.py (top level: `eval.py episodes=N workers=W`) and by
# train.py's evaluation after training (`eval`: `train.py eval.episodes=N eval.workers=W`).
# The benchmark itself is chosen apart: eval.py benchmark=NAME, train.py eval.benchmark=NAME.
episodes: null          # episodes per cell; null = the benchmark's episodes_per_cell
workers: 2              # rollout processes, each builds its env and policy once (2 cores: 264 s vs 428 s per 100 episodes with 1)
replan_every: 4         # re-query every 4 steps (half the K=8 chunk: closed loop); null = each chunk open-loop
max_steps: null         # per episode; null = the benchmark env's horizon
videos_per_cell: 2      # the first N episodes of every cell are saved as mp4 and to TensorBoard
seed: null              # null = the benchmark's seed (scenes are paired across cells)
progress: true
