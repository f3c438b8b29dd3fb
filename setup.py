from setuptools import find_packages, setup

setup(
    name="torchrl_hdt",
    version="0.1.0",
    description="Hyper-Decision Transformer (HDT) as TorchRL components: adapt a pretrained "
    "Decision Transformer to an unseen task from one demonstration.",
    packages=find_packages(include=["torchrl_hdt", "torchrl_hdt.*"]),
    python_requires=">=3.10",
    install_requires=[
        "torch>=2.4,<2.15",
        "torchrl>=0.14,<0.15",
        "tensordict>=0.14,<0.15",
        "gymnasium>=1.2",
        "metaworld>=3.1,<3.2",
        "mujoco>=3.3",
        "gymnasium-robotics>=1.4,<1.5",
        "tqdm>=4.60",
        "matplotlib>=3.7",
        "scikit-learn>=1.3",  # t-SNE of the generated adapters (python -m torchrl_hdt.reproduce)
    ],
    extras_require={
        # the tests include the benchmarks' smoke run, whose peer is TorchRL's DTActor (HF GPT2)
        "test": ["pytest>=7", "pytest-timeout>=2", "hydra-core>=1.3", "transformers>=4.40,<6"],
        "bench": ["transformers>=4.40,<6"],
        "hydra": ["hydra-core>=1.3", "omegaconf>=2.3"],
    },
)
