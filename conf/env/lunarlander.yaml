name: lunarlander
id: LunarLander-v3   # needs gymnasium's box2d extra: pip install -e ".[box2d]"
episodes: 400
