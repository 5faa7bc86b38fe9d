<?xml version="1.0" encoding="utf-8"?>
<!-- Shallow sea with water that absorbs and scatters: the scene of water.xml (a Phillips
     wave surface, dielectric with IOR 1.33, over a sandy sea floor, both height fields,
     under a sunsky sky with its sun disc off), the water now a homogeneous medium, the
     interior of the wave surface (below it: its normals point up). The floor has no
     medium of its own: rays reflected by it stay in the water they came through.

     Per metre, clear sea water: absorption 0.45 (red), 0.08 (green), 0.03 (blue), as
     pure water absorbs, plus scattering 0.05 by particles (forward, Henyey-Greenstein
     g = 0.8), i.e. sigma_t = 0.5, 0.13, 0.08 and albedo 0.1, 0.38, 0.62. Over 1.5 m of depth near the camera and 6 m far from it (and twice
     that along the path down and up) the sand turns from yellow-green to blue-green
     and the deep water glows with in-scattered sky light.

     Mitsuba's volpath is named on purpose: mi_heightfield.load_file (and the command
     line) switch it to hf_volpath with the same parameters, which sees the height
     fields; mi-heightfield render scenes/water_volume.xml renders it. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="640"/>
    <default name="resy" value="480"/>

    <integrator type="volpath">
        <integer name="max_depth" value="8"/>
        <integer name="rr_depth" value="6"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="50"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="1000"/>
        <transform name="to_world">
            <lookat origin="0, -26, 4" target="0, -12, -2.5" up="0, 0, 1"/>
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

    <!-- Skylight of a sun behind the camera (from the south-south-east, 25 degrees high),
         the sun disc itself switched off (sun_scale 0): sunlight reaches the sea floor only
         through the specular water surface (caustics), which a unidirectional path tracer
         finds only when a diffuse bounce happens to point at the 0.5-degree disc, i.e. as
         fireflies; and shadow rays towards it are blocked by the water. The sky, brighter
         towards the sun, lights the floor smoothly. sky_scale 6 is the exposure. -->
    <emitter type="sunsky">
        <vector name="sun_direction" x="0.30" y="-0.86" z="0.42"/>
        <float name="turbidity" value="4"/>
        <float name="sun_scale" value="0"/>
        <float name="sky_scale" value="6"/>
    </emitter>

    <!-- Water surface; the water below it. -->
    <shape type="heightfield">
        <string name="filename" value="waves.exr"/>
        <float name="scale" value="1"/>
        <transform name="to_world">
            <scale x="32" y="32" z="1"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.33"/>
            <float name="ext_ior" value="1.000277"/>
        </bsdf>
        <medium type="homogeneous" name="interior">
            <rgb name="sigma_t" value="0.5, 0.13, 0.08"/>
            <rgb name="albedo" value="0.1, 0.38, 0.62"/>
            <phase type="hg">
                <float name="g" value="0.8"/>
            </phase>
        </medium>
    </shape>

    <!-- Sea floor, below the lowest wave trough everywhere. -->
    <shape type="heightfield">
        <string name="filename" value="seafloor.exr"/>
        <float name="scale" value="1"/>
        <transform name="to_world">
            <scale x="32" y="32" z="1"/>
        </transform>
        <!-- Sand colours of the same grid (seafloor_color.png, pixel (r, c) = sample (r, c));
             to_uv maps the field's uv = (c, r) / 256 onto the pixel centres (c + 0.5, r + 0.5)
             / 257, so the bilinear lookup returns each sample's own pixel. -->
        <bsdf type="diffuse">
            <texture type="bitmap" name="reflectance">
                <string name="filename" value="seafloor_color.png"/>
                <string name="wrap_mode" value="clamp"/>
                <transform name="to_uv">
                    <scale x="0.99610895" y="0.99610895"/>
                    <translate x="0.00194553" y="0.00194553"/>
                </transform>
            </texture>
        </bsdf>
    </shape>
</scene>
