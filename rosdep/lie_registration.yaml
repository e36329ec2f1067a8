# rosdep rules for the keys lie_registration uses that ros/rosdistro does not
# define (rosdep/keys.yaml says where every key of package.xml is defined).
# Named by rosdistro's rules: python3-<name>-pip for PyPI-only packages.
# To let rosdep resolve them (docs/node.md, "Install"):
#   echo "yaml file://$PWD/rosdep/lie_registration.yaml" | \
#     sudo tee /etc/ros/rosdep/sources.list.d/50-lie-registration.list
#   rosdep update
python3-kiss-icp-pip:
  '*':
    pip:
      packages: [kiss-icp]
python3-small-gicp-pip:
  '*':
    pip:
      packages: [small_gicp]
python3-plyfile-pip:
  '*':
    pip:
      packages: [plyfile]
python3-pydantic-pip:
  '*':
    pip:
      packages: [pydantic]

python3-gtsam-pip:
  '*':
    pip:
      packages: [gtsam]

python3-threadpoolctl:
  debian: [python3-threadpoolctl]
  ubuntu: [python3-threadpoolctl]
