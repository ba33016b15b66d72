# One Bellman step on batch_size rows per iteration; backward_steps is ignored.
name: dqn
