backend: wandb         # offline mode; needs: pip install -e ".[loggers]"
project: torchrl-dqbs
