"""ccert: controller certification (Park 2008; Vinnicombe ν-gap).

Subpackages: ``ccert.workers`` (numerics), ``ccert.schemas`` (formats),
``ccert.service`` (coordinator).
"""

__version__ = "0.1.0"
