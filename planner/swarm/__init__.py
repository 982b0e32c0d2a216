"""Swarm control: the distributed velocity law and everything that flies it offline.

``control`` (the pigeon-inspired law) and ``kernels`` (its compiled inner loop),
``hierarchy`` (leader-follower networks), ``neighbours`` (what one agent makes of the
states it hears), ``flocking`` (the baseline), ``formation`` (start positions),
``dynamics`` (the vehicle model), ``simulation`` (the offline run) and ``metrics`` (the
passage's safety and efficiency figures, offline and in flight alike).
"""
