<?xml version="1.0"?>
<!-- Lets Drake resolve package://vmc_models/<name>.sdf (e.g. in model directives); see sim/models/__init__.py. -->
<package format="2">
  <name>vmc_models</name>
  <version>0.1.0</version>
  <description>Visuomotor Correspondence's own robot and object models (iiwa 14, WSG 50, table, objects).</description>
  <maintainer email="maintainers@example.invalid">Visuomotor Correspondence</maintainer>
  <license>Project license</license>
</package>
