<?xml version="1.0" encoding="utf-8"?>
<!-- A closed room lit by an area light on its ceiling, with a height-field floor (fBm
     relief up to 15 cm, room_floor.exr) under ordinary Mitsuba shapes: a rough gold
     sphere, a glass sphere and a blue cube, all resting on the relief.

     Units: metres, z up. The room's inside is x, y in [-2, 2], z in [0, 2.8]: five
     rectangles (Mitsuba's rectangle is [-1, 1]^2 facing +z, turned to face inwards;
     red left wall, green right wall, white rest) and the field as the floor, with the
     same 4 m x 4 m footprint. The shapes rest on the relief (heights found from
     room_floor.exr): each sphere's centre is as low as it goes without cutting into the
     floor (less 3 mm), the cube's bottom sits at the mean floor height under it, 8 cm,
     half-way between the lowest (5 cm) and highest (11 cm) point of its footprint. The camera stands near the front wall looking down into the room. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="640"/>
    <default name="resy" value="480"/>

    <integrator type="hf_path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="62"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0.3, -1.9, 1.15" target="0, 0.6, 0.35" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.72, 0.71, 0.68"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.63, 0.07, 0.05"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.12, 0.45, 0.10"/>
    </bsdf>

    <!-- Area light: 1.4 m x 1.4 m, just below the ceiling, facing down (large and dim
         rather than small and bright: fewer fireflies from light seen through the glass). -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="0.7" y="0.7"/>
            <rotate x="1" angle="180"/>
            <translate x="0" y="0.2" z="2.79"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="4.6, 4.3, 3.7"/>
        </emitter>
    </shape>

    <!-- Ceiling (facing down). -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="2" y="2"/>
            <rotate x="1" angle="180"/>
            <translate z="2.8"/>
        </transform>
        <ref id="white"/>
    </shape>
    <!-- Back wall, y = 2 (facing -y). -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="2" y="1.4"/>
            <rotate x="1" angle="90"/>
            <translate y="2" z="1.4"/>
        </transform>
        <ref id="white"/>
    </shape>
    <!-- Front wall, y = -2 (facing +y), behind the camera. -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="2" y="1.4"/>
            <rotate x="1" angle="-90"/>
            <translate y="-2" z="1.4"/>
        </transform>
        <ref id="white"/>
    </shape>
    <!-- Left wall, x = -2 (facing +x). -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="1.4" y="2"/>
            <rotate y="1" angle="90"/>
            <translate x="-2" z="1.4"/>
        </transform>
        <ref id="red"/>
    </shape>
    <!-- Right wall, x = 2 (facing -x). -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="1.4" y="2"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" z="1.4"/>
        </transform>
        <ref id="green"/>
    </shape>

    <!-- Floor: the height field, heights in metres (scale 1), footprint 4 m x 4 m. -->
    <shape type="heightfield">
        <string name="filename" value="room_floor.exr"/>
        <float name="scale" value="1"/>
        <transform name="to_world">
            <scale x="2" y="2" z="1"/>
        </transform>
        <!-- Polished stone: the reflections of the walls and objects show the relief. -->
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.55, 0.47, 0.37"/>
            <float name="alpha" value="0.06"/>
        </bsdf>
    </shape>

    <!-- Rough gold sphere, r = 0.45 m. -->
    <shape type="sphere">
        <point name="center" x="-0.75" y="0.55" z="0.546"/>
        <float name="radius" value="0.45"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <float name="alpha" value="0.2"/>
        </bsdf>
    </shape>

    <!-- Glass sphere, r = 0.33 m. -->
    <shape type="sphere">
        <point name="center" x="0.68" y="-0.2" z="0.421"/>
        <float name="radius" value="0.33"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
        </bsdf>
    </shape>

    <!-- Blue cube, 0.6 m wide, turned 30 degrees. -->
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate z="1" angle="30"/>
            <translate x="0.55" y="1.05" z="0.38"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.10, 0.22, 0.55"/>
        </bsdf>
    </shape>
</scene>
