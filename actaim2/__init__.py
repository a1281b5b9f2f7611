"""actaim2: unsupervised discovery and execution of interaction modes of articulated objects.

Built on torchrl and ManiSkill3. Subpackages:

- :mod:`actaim2.envs`: procedural / PartNet-Mobility objects, the ManiSkill task, the torchrl env.
- :mod:`actaim2.keys`: the TensorDict key schema.
- :mod:`actaim2.collectors`: samplers (torchrl policies), the success filter, the iterative collection loop, the dataset.
- :mod:`actaim2.modules`: image encoders, mode selectors (CGMVAE, VQ-VAE), the action predictor, the policy.
- :mod:`actaim2.objectives`: the losses.
- :mod:`actaim2.trainers`: training, loading and evaluating the models (the shared loop :func:`~actaim2.trainers.fit`).
- :mod:`actaim2.evaluation`: closed-loop evaluation and its figures.
"""

__version__ = "0.1.0"
