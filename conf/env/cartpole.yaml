name: cartpole
id: CartPole-v0   # 200 steps per episode
episodes: 200
