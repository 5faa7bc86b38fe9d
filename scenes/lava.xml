<?xml version="1.0" encoding="utf-8"?>
<!-- The Jacksboro DEM of textured.xml at dusk, its lowest valleys filled with glowing lava:
     the height field carries an area light whose radiance is a bitmap over its uv
     (jacksboro_glow.exr, made by make_inputs.py: one pixel per sample, laid on the samples
     by the same to_uv as the colour map). The lava lights the valley walls and the ridges
     around it; hf_path samples the light by the bitmap's own distribution, where it glows,
     and a faint sky from the north-west lights the rest. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="640"/>
    <default name="resy" value="480"/>

    <integrator type="hf_path">
        <integer name="max_depth" value="6"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="1000"/>
        <transform name="to_world">
            <lookat origin="-11, -13, 14" target="0, 0, 1" up="0, 0, 1"/>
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

    <!-- Dusk: a low, dim light from the north-west and a deep blue sky. -->
    <emitter type="directional">
        <vector name="direction" x="0.68" y="-0.68" z="-0.26"/>
        <rgb name="irradiance" value="0.45, 0.36, 0.40"/>
    </emitter>
    <emitter type="constant">
        <rgb name="radiance" value="0.04, 0.05, 0.09"/>
    </emitter>

    <shape type="heightfield" id="ground">
        <string name="filename" value="jacksboro.exr"/>
        <float name="scale" value="0.003"/>
        <boolean name="flip_normals" value="true"/>
        <transform name="to_world">
            <scale x="15.0265" y="-15.9057" z="1"/>
        </transform>
        <bsdf type="diffuse">
            <texture type="bitmap" name="reflectance">
                <string name="filename" value="jacksboro_color.png"/>
                <string name="wrap_mode" value="clamp"/>
                <transform name="to_uv">
                    <scale x="0.99751861" y="0.99709302"/>
                    <translate x="0.00124069" y="0.00145349"/>
                </transform>
            </texture>
        </bsdf>
        <emitter type="area">
            <texture type="bitmap" name="radiance">
                <string name="filename" value="jacksboro_glow.exr"/>
                <boolean name="raw" value="true"/>
                <string name="wrap_mode" value="clamp"/>
                <transform name="to_uv">
                    <scale x="0.99751861" y="0.99709302"/>
                    <translate x="0.00124069" y="0.00145349"/>
                </transform>
            </texture>
        </emitter>
    </shape>
</scene>
