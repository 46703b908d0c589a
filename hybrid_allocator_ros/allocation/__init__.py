"""Allocation core: the hybrid method of Omerdic, Toal & Dooly (2019), pure NumPy, no rclpy.

>>> from hybrid_allocator_ros.allocation import HybridAllocator
>>> alloc = HybridAllocator(fault_bounds=[1.0, 1.0, 1.0, 1.0])
>>> r = alloc.allocate([0.5, 0.0, 0.0])
>>> r.setpoints.tolist(), r.iterations, r.region
([50, 50, 50, 50], 0, 'pseudoinverse')
"""

from . import codegen
from .allocator import (AllocationResult, check_fault_bounds, fault_bounds_list, HybridAllocator,
                        MODES)
from .geometry import (attainable_halfspaces, attainable_volume, DEFAULT_B, fault_weights,
                       manoeuvrability, polytope_faces, polytope_volume, pseudoinverse_halfspaces,
                       pseudoinverse_region_volume, weighted_pseudoinverse, zonotope_facets)
from .output import OutputStage

__all__ = [
    'AllocationResult', 'check_fault_bounds', 'DEFAULT_B', 'codegen', 'fault_bounds_list',
    'HybridAllocator', 'MODES', 'OutputStage',
    'attainable_halfspaces', 'attainable_volume', 'fault_weights', 'manoeuvrability',
    'polytope_faces', 'polytope_volume', 'pseudoinverse_halfspaces',
    'pseudoinverse_region_volume', 'weighted_pseudoinverse', 'zonotope_facets',
]
