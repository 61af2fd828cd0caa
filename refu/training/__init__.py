"""Training: losses and one trainer per stage (only the initial stage so far), single process or torchrun."""
