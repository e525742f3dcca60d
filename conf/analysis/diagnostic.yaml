# The language-action diagnostic (paper Sec. Analysis; appendices "Language-Action Diagnostic"
# and "Quantification of Misalignment").
#   python analyze.py analysis=diagnostic ckpt=PATH [analysis.mode=dataset|rollout|both]
#   python analyze.py analysis=diagnostic ckpt=ground_truth data=tabletop   # sanity check: all 100%
_target_: anchoralign.analysis.diagnostic.run
_recursive_: false
name: diagnostic
ckpt: ${ckpt}
device: ${device}
data: ${oc.select:data,null}
seed: ${seed}
mode: dataset            # dataset | rollout | both
language_probe: generate # generate (templated question, greedy answer) | align_head (W_lm W_proj h_pre; direction only) | none
max_new_tokens: 8
batch_size: 16
# dataset setting
episodes: all            # all | val | train (the DataModule's split)
max_episodes: 10
max_frames_per_axis: 10  # language-head frames per axis and episode (grasp keeps its 3 x 10)
axes: [direction, task_completion, grasp, orientation]
rules:                   # the appendix's thresholds; units convert our OSC_POSE actions
  direction_mu: 0.001    # metres
  consistency_k: 5
  gripper_theta: 0.5
  grasp_frames_per_stage: 10
  orientation_window: 7
  orientation_noise_deg: 0.57
  orientation_norot_deg: 1.0
  translation_unit: 0.05 # metres per action unit
  rotation_unit: 0.5     # radians per action unit
  seed: ${seed}
# rollout setting (through the evaluation harness, one worker)
benchmark: tabletop
rollout_episodes: 10     # per cell
replan_every: null       # null: open-loop chunks
max_steps: null
expert_truth: true       # ground truth = the scripted expert's action in the policy's state
# templated questions per axis (language_probe=generate); null keeps ours (task completion: the paper's).
# {task} is the episode's instruction. E.g. the embedded VLM's own pretraining phrasing:
#   analysis.questions.direction='which way should the gripper move to {task} ?'
questions:
  direction: null
  task_completion: null
  grasp: null
  orientation: null
