"""patchcl: an OpenCL renderer of bicubic patches by Catmull subdivision.

The Python package `patchcl` lives in host/; the OpenCL sources in kernels/ ship inside it as the
subpackage `patchcl.kernels`, the scenes as `patchcl.scenes` (found at run time through
importlib.resources).
"""
from setuptools import setup

setup(
    name="patchcl",
    version="0.1.0",
    description="Catmull-subdivision renderer of bicubic patches in OpenCL",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    license="MIT",
    python_requires=">=3.10",
    packages=["patchcl", "patchcl.kernels", "patchcl.scenes"],
    package_dir={"patchcl": "host", "patchcl.kernels": "kernels", "patchcl.scenes": "scenes"},
    package_data={"patchcl.kernels": ["*.cl", "*.h"],
                  "patchcl.scenes": ["*.json", "*.bpt", "textures/*.png", "textures/*.md"]},
    install_requires=["numpy>=1.22", "pyopencl[pocl]>=2022.1", "OpenImageIO>=2.5", "fileseq>=1.15", "tqdm>=4.60"],
    extras_require={"dist": ["dask[distributed]>=2023.1"], "test": ["pytest>=7", "dask[distributed]>=2023.1"]},
    entry_points={"console_scripts": ["patchcl = patchcl.cli:main"]},
)
