"""The deep method (paper section 4): StarGAN-v2-style unpaired translation
between the domains face and caricature, on meshes, with SpiralNet++ spiral
convolutions and COMA-style quadric-decimation down/up-sampling.

Needs the optional ``deep`` extra (PyTorch); importing this package does not
import torch, its modules do.

Public API
----------
generators.deep.method.PARAMS, caricaturize  -- the registry's entry point (method id ``deep``)
generators.deep.model.load_model, DeepModel  -- a trained model and its inference
generators.deep.train.Trainer, TrainConfig   -- training, checkpoints, resume
generators.deep.networks                     -- SpiralConv, Generator, MappingNetwork,
                                                StyleEncoder, Discriminator
generators.deep.mesh_ops                     -- spiral sequences, decimation hierarchy
generators.deep.evaluate                     -- domain classifier, identity measure
"""
