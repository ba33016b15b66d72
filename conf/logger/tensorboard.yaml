backend: tensorboard   # needs: pip install -e ".[loggers]"
