"""GRPO: answer parsing, jitted rewards, the loss, the step and the trainer."""
