"""actaim2: unsupervised discovery and execution of interaction modes of articulated objects.

Built on torchrl and ManiSkill3. Subpackages:

- :mod:`actaim2.envs`: procedural / PartNet-Mobility objects, the ManiSkill task, the torchrl env.
- :mod:`actaim2.keys`: the TensorDict key schema.
"""

__version__ = "0.1.0"
