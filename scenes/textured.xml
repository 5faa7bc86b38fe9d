<?xml version="1.0" encoding="utf-8"?>
<!-- The Jacksboro DEM (as in terrain.xml: kilometres, x = east, y = north, row 0 to the
     north, vertical exaggeration 3) coloured by a bitmap texture through the height
     field's uv, lit by a directional sun from the north-west and a constant sky; the
     camera looks north-east across the terrain from above its south-west corner.

     jacksboro_color.png (made by make_inputs.py) is matplotlib's 'terrain' colormap over
     the same 344 x 403 samples, softly hill-shaded: pixel (r, c) is the colour of sample
     (r, c). The field's uv at sample (r, c) is (c / 402, r / 343) and Mitsuba's bitmap
     texture puts pixel (r, c)'s centre at ((c + 0.5) / 403, (r + 0.5) / 344) (image row 0
     at v = 0, so no flip), so to_uv maps one onto the other:
     u' = u * 402/403 + 0.5/403, v' = v * 343/344 + 0.5/344, and the bilinear lookup
     returns exactly each sample's own pixel. -->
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

    <!-- Sun from the north-west, 40 degrees high (the direction light travels). -->
    <emitter type="directional">
        <vector name="direction" x="0.5417" y="-0.5417" z="-0.6428"/>
        <rgb name="irradiance" value="2.2, 2.08, 1.87"/>
    </emitter>
    <emitter type="constant">
        <rgb name="radiance" value="0.22, 0.26, 0.32"/>
    </emitter>

    <shape type="heightfield">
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
    </shape>
</scene>
