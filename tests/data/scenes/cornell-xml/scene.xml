<scene version="3.0.0">
    <!-- A Cornell-style box: an OBJ block and a glass sphere, the ceiling light in view.
         The gaussian filter is deliberately not a box: the loader must replace it. -->
    <default name="spp" value="16"/>
    <default name="res" value="64"/>

    <integrator type="path">
        <integer name="max_depth" value="6"/>
        <integer name="rr_depth" value="3"/>
        <boolean name="hide_emitters" value="false"/>
    </integrator>

    <sensor type="perspective" id="camera">
        <float name="fov" value="39.3"/>
        <transform name="to_world">
            <lookat origin="0, 0, 3.9" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="48"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <include filename="parts/materials.xml"/>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <translate y="-1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <translate y="1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back_wall">
        <transform name="to_world">
            <translate z="-1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="left_wall">
        <transform name="to_world">
            <rotate y="1" angle="90"/>
            <translate x="-1"/>
        </transform>
        <ref id="red"/>
    </shape>
    <shape type="rectangle" id="right_wall">
        <transform name="to_world">
            <rotate y="1" angle="-90"/>
            <translate x="1"/>
        </transform>
        <ref id="green"/>
    </shape>
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.3" y="0.3"/>
            <rotate x="1" angle="90"/>
            <translate y="0.99"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="17, 15, 12"/>
        </emitter>
    </shape>

    <shape type="obj" id="block">
        <string name="filename" value="meshes/block.obj"/>
        <boolean name="face_normals" value="true"/>
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate y="1" angle="20"/>
            <translate x="-0.35" y="-0.7" z="-0.3"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="sphere" id="glass_ball">
        <point name="center" x="0.4" y="-0.65" z="0.2"/>
        <float name="radius" value="0.35"/>
        <ref id="glass"/>
    </shape>
</scene>
