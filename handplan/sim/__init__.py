"""The simulated hand: the pymunk planar hand (`planar_hand`) and its parameters (`hand_params`).

    from handplan.sim.planar_hand import PlanarHand
    hand = PlanarHand("cyl35", "blue", seed=0)
    hand.grasp(); hand.step((1, -1)); row = hand.observe()
"""
