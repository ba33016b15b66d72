name: cartpole_v1
id: CartPole-v1   # 500 steps per episode: TorchRL's DQN recipe's env
episodes: 500
