name: acrobot
id: Acrobot-v1
episodes: 200
