"""Training of the baselines and of BiliVLA (IL CNN, SFT, GRPO)."""
